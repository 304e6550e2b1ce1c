"""The world the seed drives in, and the robot's *true* geometry, as plain data.

The seed's Part 4 starts at the origin facing +x and sends four "turn left 90 degrees,
then drive" goals per lap, (0, 3.75), (0, 2.9), (0, 3.75), (0, 2.9): a counter-clockwise
rectangle with corners (0, 0), (0, 3.75), (-2.9, 3.75), (-2.9, 0). The boxes stand
inside it, at least 0.6 m from the path.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from shared.messages import Box
from shared.params import NOMINAL_RADIUS, NOMINAL_SEPARATION

COURSE_CORNERS: list[tuple[float, float]] = [(0.0, 0.0), (0.0, 3.75), (-2.9, 3.75), (-2.9, 0.0)]

BOXES: list[Box] = [
    Box(name="box_south", center=(-1.45, 0.90, 0.20), size=(0.6, 0.6, 0.4)),
    Box(name="box_middle", center=(-1.45, 1.875, 0.30), size=(0.6, 0.6, 0.6)),
    Box(name="box_north", center=(-1.45, 2.85, 0.20), size=(0.6, 0.6, 0.4)),
]


@dataclass(frozen=True)
class TrueRobot:
    """What the robot really is; only the simulator reads this."""

    radius_left: float = NOMINAL_RADIUS
    radius_right: float = NOMINAL_RADIUS
    separation: float = NOMINAL_SEPARATION
    # N m per wheel motor. Measured on the square of 4 x (90 deg, 2.5 m): up to 0.15 N m
    # the wheels never slip (odometry within 0.3 mm of truth); from 0.2 N m on the
    # start-up impulse makes them slip and odometry drifts by centimetres per lap.
    wheel_torque_limit: float = 0.1
    wheel_friction: float = 1.0
    chassis_mass: float = 2.0  # kg
    wheel_mass: float = 0.2  # kg
    joints: tuple[str, str] = field(default=("left_wheel_joint", "right_wheel_joint"))

    def validate(self) -> None:
        for name in ("radius_left", "radius_right", "separation", "wheel_torque_limit"):
            value = getattr(self, name)
            if not value > 0.0:
                raise ValueError(f"{name} must be positive, got {value}")
        if abs(self.radius_left - self.radius_right) > 0.5 * min(self.radius_left, self.radius_right):
            raise ValueError("wheel radii differ by more than half: not a robot that drives")
