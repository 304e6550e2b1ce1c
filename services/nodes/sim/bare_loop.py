"""The simulator's physics with the controller and odometry math in one process, no
messaging: what `wheelmesh bench` measures the mesh against.

Run as its own process by the bench (`python -m services.nodes.sim.bare_loop ...`), so
that the tools reach the sim only through a process boundary; prints one JSON object.
- `overhead --laps N --control-hz H --ticks T [--mode closed-loop --control-period P]`:
  wall time of T ticks of the boxes mission, stepping the same world for the same number
  of physics steps with the same controller, control period and latency as the mesh;
- `accuracy --laps N`: one joint-state stream of an N-lap closed-loop mission of a robot
  whose true geometry is not the nominal one, integrated the seed's way (nominal r and l,
  Euler on the wheel velocities sampled by a 20 Hz timer) and ours (least-squares
  calibration on an in-process drive, exact arc on the encoder positions).
"""

from __future__ import annotations

import argparse
import json
import math
import time

from services.nodes.sim.physics import Physics
from services.nodes.sim.robot import TrueRobot
from services.nodes.sim.service import Pacing
from shared.contract.course import lap_goals
from shared.contract.params import RobotParams
from shared.core.calibration import Observations
from shared.core.goal_executor import CLOSED_LOOP, OPEN_LOOP, GoalExecutor
from shared.core.kinematics import ArcOdometry, EulerVelocityOdometry, wrap_angle

SEED_TIMER_S = 0.05  # the seed's odometry node integrated on a 20 Hz timer
ACCURACY_ROBOT = {"radius_left": 0.0505, "radius_right": 0.0495, "separation": 0.33}  # true, unknown to both
CALIBRATION_SEGMENTS = [(3.0, 3.0), (-1.0, 1.0), (1.0, -1.0), (2.0, 3.0), (3.0, 1.5), (0.5, 2.5)] * 2
CALIBRATION_SEGMENT_TICKS = 120  # 2 s at 60 Hz


def overhead(laps: int, control_hz: float, ticks: int, mode: str = OPEN_LOOP, control_period: int = 1) -> dict:
    """Closed loop as the mesh's controller runs it: a new command every `control_period`
    ticks, computed from the odometry of one period before."""
    pacing = Pacing(control_hz=control_hz)
    timebase = pacing.timebase
    physics = Physics(TrueRobot(), physics_hz=pacing.physics_hz)
    robot = physics.robots[0]
    executor = GoalExecutor(RobotParams().geometry, mode=mode)
    executor.add_goals(lap_goals(laps))
    odometry = ArcOdometry(RobotParams().geometry)
    steps = timebase.steps_per_tick
    poses: dict[int, tuple[float, float, float]] = {}
    left = right = 0.0
    start = time.perf_counter()
    for tick in range(ticks):
        stamp = timebase.tick_stamp_ns(tick)
        positions, _velocities = robot.wheel_states()
        robot.pose()
        odometry.update(stamp, *positions)
        poses[tick] = (odometry.x, odometry.y, odometry.theta)
        if mode == OPEN_LOOP:
            left, right, _ = executor.step(stamp)
        elif tick % control_period == 0:
            left, right, _ = executor.step(stamp, poses.pop(tick - control_period, poses[tick]))
        robot.set_wheel_rates(left, right)
        physics.step(steps)
    elapsed = time.perf_counter() - start
    physics.close()
    return {"wall_s": elapsed}


def _least_squares_in_process(physics: Physics, steps: int) -> RobotParams:
    """The least-squares calibration of `wheelmesh calibrate`, on an in-process drive."""
    observations = Observations()
    robot = physics.robots[0]
    for left, right in CALIBRATION_SEGMENTS:
        physics.place(0, 0.0, 0.0, 0.0)
        before = (robot.wheel_states()[0], robot.pose()[:3])
        robot.set_wheel_rates(left, right)
        for _ in range(CALIBRATION_SEGMENT_TICKS):
            physics.step(steps)
            after = (robot.wheel_states()[0], robot.pose()[:3])
            observations.add(before[0], before[1], after[0], after[1])
            before = after
    fit = observations.fit()
    return RobotParams(radius_left=fit.radius_left, radius_right=fit.radius_right, separation=fit.separation,
                       method="least squares")


def accuracy(laps: int) -> dict:
    pacing = Pacing()
    timebase = pacing.timebase
    steps = timebase.steps_per_tick
    calibration_world = Physics(TrueRobot(**ACCURACY_ROBOT), physics_hz=pacing.physics_hz)
    calibrated = _least_squares_in_process(calibration_world, steps)
    calibration_world.close()
    physics = Physics(TrueRobot(**ACCURACY_ROBOT), physics_hz=pacing.physics_hz)
    robot = physics.robots[0]
    executor = GoalExecutor(calibrated.geometry, mode=CLOSED_LOOP)
    executor.add_goals(lap_goals(laps))
    ours = ArcOdometry(calibrated.geometry)
    seed = EulerVelocityOdometry(RobotParams().geometry)
    next_timer_ns = 0
    tick = 0
    while True:
        stamp = timebase.tick_stamp_ns(tick)
        positions, velocities = robot.wheel_states()  # the seed's node kept the latest velocities
        ours.update(stamp, *positions)
        while next_timer_ns <= stamp:
            seed.step(SEED_TIMER_S, *velocities)
            next_timer_ns += int(SEED_TIMER_S * 1e9)
        left, right, _ = executor.step(stamp, (ours.x, ours.y, ours.theta))
        if executor.idle:
            break
        robot.set_wheel_rates(left, right)
        physics.step(steps)
        tick += 1
    x, y, theta, _v, _omega = robot.pose()
    physics.close()
    rows = {}
    for name, estimate in (("seed (nominal, Euler on 20 Hz velocities)", seed),
                           ("wheelmesh (calibrated, exact arc on encoders)", ours)):
        error = math.hypot(estimate.x - x, estimate.y - y)
        rows[name] = {"end_error_m": error, "heading_error_rad": abs(wrap_angle(estimate.theta - theta)),
                      "error_per_m": error / ours.distance}
    seed_row, ours_row = rows.values()
    return {"laps": laps, "path_m": ours.distance, "ticks": tick, "true_robot": ACCURACY_ROBOT,
            "calibrated": {"radius_left": calibrated.radius_left, "radius_right": calibrated.radius_right,
                           "separation": calibrated.separation},
            "methods": rows, "ratio": seed_row["end_error_m"] / max(ours_row["end_error_m"], 1e-12)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m services.nodes.sim.bare_loop", description=__doc__)
    sub = parser.add_subparsers(dest="what", required=True)
    run = sub.add_parser("overhead")
    run.add_argument("--laps", type=int, required=True)
    run.add_argument("--control-hz", type=float, required=True)
    run.add_argument("--ticks", type=int, required=True)
    run.add_argument("--mode", choices=(OPEN_LOOP, CLOSED_LOOP), default=OPEN_LOOP)
    run.add_argument("--control-period", type=int, default=1)
    check = sub.add_parser("accuracy")
    check.add_argument("--laps", type=int, required=True)
    args = parser.parse_args(argv)
    if args.what == "overhead":
        result = overhead(args.laps, args.control_hz, args.ticks, args.mode, args.control_period)
    else:
        result = accuracy(args.laps)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
