"""The floor is isotropic: a lap's odometry error does not depend on the robot's heading
(PyBullet's default solver, stopping early, left friction unsolved by how the motion split
between world X and Y: docs/results.md, "An isotropic floor"). PyBullet alone, in this
process: no mesh."""

from __future__ import annotations

import math

import pytest

from services.nodes.sim.physics import Physics
from services.nodes.sim.robot import TrueRobot
from shared.contract.params import NOMINAL_RADIUS, NOMINAL_SEPARATION

STEPS_PER_TICK = 4  # 240 Hz physics, 60 Hz ticks
FORWARD_RATE = 3.0  # rad/s of both wheels: 0.15 m/s
TURN_RATE = 1.5  # rad/s, opposite wheels


def one_lap_odometry_error(heading: float) -> tuple[float, float]:
    """(heading error rad, position error m) of the odometry, integrated on the exact arc from
    the wheel encoders, after the seed's lap (4 x forward 3.75 m, rotate +pi/2) started at
    `heading` on the open floor."""
    physics = Physics(TrueRobot(), physics_hz=240.0, world="open", starts=[(0.0, 0.0, heading)])
    robot = physics.robots[0]
    x, y, theta, _, _ = robot.pose()
    (left, right), _ = robot.wheel_states()
    turn_s = (math.pi / 2) / (2 * TURN_RATE * NOMINAL_RADIUS / NOMINAL_SEPARATION)
    for _ in range(4):
        for rates, seconds in (((FORWARD_RATE, FORWARD_RATE), 3.75 / (FORWARD_RATE * NOMINAL_RADIUS)),
                               ((-TURN_RATE, TURN_RATE), turn_s)):
            robot.set_wheel_rates(*rates)
            for _ in range(round(seconds * 60)):
                physics.step(STEPS_PER_TICK)
                (new_left, new_right), _ = robot.wheel_states()
                d_left, d_right = (new_left - left) * NOMINAL_RADIUS, (new_right - right) * NOMINAL_RADIUS
                left, right = new_left, new_right
                distance, turn = (d_left + d_right) / 2, (d_right - d_left) / NOMINAL_SEPARATION
                if abs(turn) > 1e-12:
                    x += distance / turn * (math.sin(theta + turn) - math.sin(theta))
                    y -= distance / turn * (math.cos(theta + turn) - math.cos(theta))
                else:
                    x += distance * math.cos(theta)
                    y += distance * math.sin(theta)
                theta += turn
    true_x, true_y, true_theta, _, _ = robot.pose()
    physics.close()
    return math.remainder(theta - true_theta, math.tau), math.hypot(x - true_x, y - true_y)


@pytest.mark.parametrize("heading", [0.0, 0.1, 0.2, math.pi / 4])
def test_a_lap_turned_by_any_heading_leaves_the_odometry_on_the_truth(heading):
    heading_error, position_error = one_lap_odometry_error(heading)
    print(f"lap from heading {heading:.3f} rad: odometry {heading_error * 1e6:+.2f} urad, "
          f"{position_error * 1e3:.4f} mm from the truth")
    # Measured: at most 0.1 urad and 0.00 mm; before, +8 to -2703 urad and up to 7.2 mm.
    assert abs(heading_error) < 1e-6
    assert position_error < 1e-5
