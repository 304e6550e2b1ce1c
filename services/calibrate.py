"""`wheelmesh calibrate`: recover the robot's effective geometry by driving it.

Starts its own simulator in lockstep (pass `--sim-arg=--true-separation=0.33` and the like
to calibrate a robot that is not the nominal one), joins it as the lockstep participant
that commands the wheels, and never reads the simulator's true parameters: only wheel
encoders and ground truth. Then:
1. the seed's method: N straight runs and N spins at 1 rad/s for 4 s (Tables 1 and 2),
   medians and MAD, r and l; k_f from a move to (1, 0) and k_r from a rotation of pi;
2. least squares on the ticks of mixed-motion segments: r_L, r_R, b with standard errors;
3. UMBmark: n clockwise and n counter-clockwise squares driven on odometry, before and
   after its correction;
4. a report: each method's parameters and the odometry error it gives on a held-out
   path none was fitted on (one lap of the seed's rectangle);
and writes `calibration.toml` (least squares geometry, gains measured with it).
"""

from __future__ import annotations

import argparse
import logging
import math
import random
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

import msgspec
import numpy as np

from services.launcher import ServiceProcess
from services.wheel_driver import LockstepWheelDriver, Snapshot
from shared.bus import Bus, RequestError
from shared.calibration import fit_least_squares, pose_increment, seed_estimate, umbmark
from shared.goal_executor import CLOSED_LOOP, GoalExecutor
from shared.inverse_kinematics import DRIVE_WHEEL_SPEED, ROTATE_WHEEL_SPEED
from shared.keys import Keys
from shared.kinematics import ArcOdometry, wrap_angle
from shared.messages import Goal, ResetReply, ResetRequest, SimInfo
from shared.params import RobotParams, dump_params
from shared.service import ConfigError
from shared.zenoh_session import build_config, free_port, open_session

log = logging.getLogger("wheelmesh.calibrate")
SEED_RATE, SEED_DURATION = 1.0, 4.0  # rad/s, s: the seed's experiment
HELD_OUT_LEGS = (3.75, 2.9, 3.75, 2.9)  # one lap of the seed's rectangle


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--runs", type=int, default=10, help="straight runs and spins for the seed's method")
    parser.add_argument("--segments", type=int, default=40, help="mixed-motion segments for least squares")
    parser.add_argument("--umbmark-runs", type=int, default=5, help="squares each way for UMBmark")
    parser.add_argument("--side", type=float, default=2.0, help="UMBmark square side, m")
    parser.add_argument("--output", type=Path, default=Path("calibration.toml"), help="the parameter file to write")
    parser.add_argument("--endpoint", default=None, help="where the calibration's own simulator listens "
                                                         "(default: a free loopback port)")
    parser.add_argument("--sim-arg", action="append", default=[], metavar="ARG",
                        help="extra argument for its `wheelmesh sim`, e.g. --sim-arg=--true-separation=0.33")
    parser.add_argument("--seed", type=int, default=1, help="random seed of the mixed-motion segments")
    parser.add_argument("--log-dir", type=Path, default=Path("runs/calibration"), help="where the sim logs")


def run(args: argparse.Namespace) -> int:
    if args.runs < 3 or args.segments < 3 or args.umbmark_runs < 1 or not 0.5 <= args.side <= 5:
        raise ConfigError("need --runs >= 3, --segments >= 3, --umbmark-runs >= 1, 0.5 <= --side <= 5")
    calibrate(args.output, sim_args=args.sim_arg, log_dir=args.log_dir, endpoint=args.endpoint, runs=args.runs,
              segments=args.segments, umbmark_runs=args.umbmark_runs, side=args.side, seed=args.seed)
    return 0


def calibrate(output: Path, *, sim_args: list[str], log_dir: Path, endpoint: str | None = None, runs: int = 10,
              segments: int = 40, umbmark_runs: int = 5, side: float = 2.0, seed: int = 1) -> Report:
    """The whole procedure against a simulator of its own; prints the report, writes `output`."""
    endpoint = endpoint or f"tcp/127.0.0.1:{free_port()}"
    sim = ServiceProcess("sim", ["sim", "--listen", endpoint, "--lockstep", "--realtime-factor", "0", *sim_args],
                         log_dir / "calibration-sim.log")
    bus = Bus(open_session(build_config(connect=[endpoint])))
    try:
        session = Calibration(bus, Keys(), progress=lambda line: print(line, file=sys.stderr, flush=True))
        report = session.run(runs, segments, umbmark_runs, side, random.Random(seed))
    finally:
        bus.close()
        sim.stop()
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_bytes(dump_params(report.params))
    print_report(report)
    print(f"\nwrote {output}: use it with --params {output}")
    return report


@dataclass
class Report:
    dx: list[float]
    dtheta: list[float]
    seed: object
    seed_params: RobotParams
    least_squares: object
    umbmark_before: object
    umbmark_after: object
    umbmark_params: RobotParams
    params: RobotParams
    held_out: dict[str, tuple[float, float]]  # method -> (end position error m, heading error rad)


class Calibration:
    def __init__(self, bus: Bus, keys: Keys, *, progress=print):
        self.bus = bus
        self.keys = keys
        self.progress = progress
        self.driver = LockstepWheelDriver(bus, keys, name="calibrate", timeout=30.0)
        self.info = self._wait_for_sim()

    def _wait_for_sim(self) -> SimInfo:
        for _ in range(120):
            try:
                return self.bus.request(self.keys.sim_info, None, SimInfo, timeout=1.0)
            except RequestError:  # not up yet
                time.sleep(0.25)
        raise RuntimeError("the calibration's simulator did not come up")

    def reset(self, theta: float = 0.0) -> Snapshot:
        reply = self.bus.request(self.keys.sim_reset, ResetRequest(theta=theta), ResetReply, timeout=10.0)
        self.driver.hold(1) if self.driver.clock else self.driver.start()
        while self.driver.clock.stamp_ns <= reply.stamp_ns:
            self.driver.hold(1)
        return self.driver.snapshot()

    # -- 1. the seed's method ------------------------------------------------------------

    def seed_runs(self, runs: int) -> tuple[list[float], list[float]]:
        dx, dtheta = [], []
        for i in range(runs):
            start = self.reset()
            end = self.driver.drive(SEED_RATE, SEED_RATE, SEED_DURATION).end
            dx.append(end.truth.x - start.truth.x)
            self.progress(f"seed method: straight run {i + 1}/{runs}: dx = {dx[-1]:.4f} m")
        for i in range(runs):
            start = self.reset()
            end = self.driver.drive(-SEED_RATE, SEED_RATE, SEED_DURATION).end
            dtheta.append(wrap_angle(end.truth.theta - start.truth.theta))
            self.progress(f"seed method: spin {i + 1}/{runs}: dtheta = {dtheta[-1]:.4f} rad")
        return dx, dtheta

    def gains(self, params: RobotParams) -> tuple[float, float]:
        """The seed's k_f (a timed move to (1, 0)) and k_r (a timed rotation of pi)."""
        radius = params.mean_radius
        start = self.reset()
        end = self.driver.drive(DRIVE_WHEEL_SPEED, DRIVE_WHEEL_SPEED, 1.0 / (DRIVE_WHEEL_SPEED * radius)).end
        k_f = 1.0 / (end.truth.x - start.truth.x)
        start = self.reset()
        seconds = math.pi * params.separation / (2 * ROTATE_WHEEL_SPEED * radius)
        end = self.driver.drive(-ROTATE_WHEEL_SPEED, ROTATE_WHEEL_SPEED, seconds).end
        turned = wrap_angle(end.truth.theta - start.truth.theta) % (2 * math.pi)  # about +pi
        return k_f, math.pi / turned

    # -- 2. least squares ----------------------------------------------------------------

    def mixed_motion(self, segments: int, rng: random.Random):
        columns = {"dphi_left": [], "dphi_right": [], "dtheta": [], "distance": []}
        for i in range(segments):
            self.reset(theta=rng.uniform(-math.pi, math.pi))
            left, right = rng.choice([(3.0, 3.0), (-1.0, 1.0), (1.0, -1.0), (2.0, 3.0), (3.0, 1.5), (0.5, 2.5)])
            scale = rng.uniform(0.4, 1.0)
            trace = [self.driver.snapshot()]
            self.driver.drive(left * scale, right * scale, rng.uniform(1.5, 3.0), trace=trace)
            for before, after in zip(trace, trace[1:], strict=False):
                _add_observation(columns, before, after)
            self.progress(f"least squares: segment {i + 1}/{segments} ({left * scale:+.2f}, {right * scale:+.2f}) rad/s")
        return fit_least_squares(*(np.asarray(columns[k]) for k in ("dphi_left", "dphi_right", "dtheta", "distance")))

    # -- 3. UMBmark ----------------------------------------------------------------------

    def squares(self, params: RobotParams, runs: int, side: float, label: str):
        errors: dict[bool, list[tuple[float, float]]] = {True: [], False: []}
        for clockwise in (True, False):
            turn = -math.pi / 2 if clockwise else math.pi / 2
            for i in range(runs):
                start = self.reset()
                end = self._drive_on_odometry(params, [Goal(x=side, y=0.0), Goal(x=0.0, y=0.0, theta=turn)] * 4)
                errors[clockwise].append((end.truth.x - start.truth.x, end.truth.y - start.truth.y))
                self.progress(f"UMBmark {label}: {'CW' if clockwise else 'CCW'} square {i + 1}/{runs}: "
                              f"end error ({errors[clockwise][-1][0]:+.4f}, {errors[clockwise][-1][1]:+.4f}) m")
        return umbmark(errors[True], errors[False], side, params.radius_left, params.radius_right, params.separation)

    def _drive_on_odometry(self, params: RobotParams, goals: list[Goal]) -> Snapshot:
        """Closed loop on an odometry of `params`, integrated here from the encoders."""
        executor = GoalExecutor(params, mode=CLOSED_LOOP)
        executor.add_goals(goals)
        odometry = ArcOdometry(params.geometry)
        snapshot = self.driver.snapshot()
        odometry.update(snapshot.stamp_ns, *snapshot.joints.position)
        while not executor.idle:
            left, right, _ = executor.step(snapshot.stamp_ns, (odometry.x, odometry.y, odometry.theta))
            snapshot = self.driver.hold(1, left, right)
            odometry.update(snapshot.stamp_ns, *snapshot.joints.position)
        return self.driver.hold(self.driver.ticks_for(0.5))

    # -- 4. held-out path ----------------------------------------------------------------

    def held_out_trace(self) -> list[Snapshot]:
        """One lap of the seed's rectangle, as raw timed wheel commands, every tick kept."""
        self.reset()
        radius, separation = self.info.nominal.radius, self.info.nominal.separation
        trace = [self.driver.snapshot()]
        for leg in HELD_OUT_LEGS:
            self.driver.drive(-ROTATE_WHEEL_SPEED, ROTATE_WHEEL_SPEED,
                              (math.pi / 2) * separation / (2 * ROTATE_WHEEL_SPEED * radius), trace=trace)
            self.driver.drive(DRIVE_WHEEL_SPEED, DRIVE_WHEEL_SPEED, leg / (DRIVE_WHEEL_SPEED * radius), trace=trace)
        self.progress("held-out path: one lap of the rectangle driven")
        return trace

    def run(self, runs: int, segments: int, umbmark_runs: int, side: float, rng: random.Random) -> Report:
        self.driver.start()
        dx, dtheta = self.seed_runs(runs)
        seed = seed_estimate(dx, dtheta, SEED_RATE, SEED_DURATION)
        seed_params = RobotParams(radius_left=seed.radius, radius_right=seed.radius, separation=seed.separation,
                                  method="seed")
        k_f, k_r = self.gains(seed_params)
        seed_params = _with(seed_params, k_f=k_f, k_r=k_r)
        fit = self.mixed_motion(segments, rng)
        nominal = RobotParams()
        before = self.squares(nominal, umbmark_runs, side, "nominal")
        umb_params = RobotParams(radius_left=before.radius_left, radius_right=before.radius_right,
                                 separation=before.separation, method="umbmark")
        after = self.squares(umb_params, umbmark_runs, side, "corrected")
        ls_params = RobotParams(radius_left=fit.radius_left, radius_right=fit.radius_right,
                                separation=fit.separation, method="least squares")
        k_f, k_r = self.gains(ls_params)
        trace = self.held_out_trace()
        held_out = {name: odometry_error(trace, p) for name, p in
                    (("nominal", nominal), ("seed", seed_params), ("least squares", ls_params),
                     ("umbmark", umb_params))}
        params = _with(ls_params, k_f=k_f, k_r=k_r, date=datetime.now(timezone.utc).isoformat(timespec="seconds"),
                       residuals={"rms_heading_rad": fit.rms_heading_residual,
                                  "rms_distance_m": fit.rms_distance_residual,
                                  "stderr_radius_left_m": fit.stderr_radius_left,
                                  "stderr_radius_right_m": fit.stderr_radius_right,
                                  "stderr_separation_m": fit.stderr_separation,
                                  "held_out_end_error_m": held_out["least squares"][0]})
        return Report(dx, dtheta, seed, seed_params, fit, before, after, umb_params, params, held_out)


def _with(params: RobotParams, **changes) -> RobotParams:
    return msgspec.structs.replace(params, **changes)


def _add_observation(columns: dict[str, list[float]], before: Snapshot, after: Snapshot) -> None:
    dtheta, distance = pose_increment((before.truth.x, before.truth.y, before.truth.theta),
                                      (after.truth.x, after.truth.y, after.truth.theta))
    columns["dphi_left"].append(after.joints.position[0] - before.joints.position[0])
    columns["dphi_right"].append(after.joints.position[1] - before.joints.position[1])
    columns["dtheta"].append(dtheta)
    columns["distance"].append(distance)


def odometry_error(trace: list[Snapshot], params: RobotParams) -> tuple[float, float]:
    """End error (position m, heading rad) of odometry with `params` over a recorded drive."""
    odometry = ArcOdometry(params.geometry)
    start = trace[0]
    odometry.reset(start.truth.x, start.truth.y, start.truth.theta)
    for snapshot in trace:
        odometry.update(snapshot.stamp_ns, *snapshot.joints.position)
    end = trace[-1].truth
    return math.hypot(odometry.x - end.x, odometry.y - end.y), abs(wrap_angle(odometry.theta - end.theta))


def print_report(r: Report) -> None:
    print("\nTable 1 - straight runs at 1 rad/s for 4 s (dx, m)")
    print("  " + "  ".join(f"{v:.4f}" for v in r.dx))
    print(f"  median {r.seed.dx_median:.5f}  MAD {r.seed.dx_mad:.2e}   (seed: median 0.20, runs 2, 6, 8, 10 late)")
    print("Table 2 - spins at 1 rad/s for 4 s (dtheta, rad)")
    print("  " + "  ".join(f"{v:.4f}" for v in r.dtheta))
    print(f"  median {r.seed.dtheta_median:.5f}  MAD {r.seed.dtheta_mad:.2e}   (seed: median 1.25, run 8 late)")
    print(f"seed method: r = {r.seed.radius:.5f} m, l = {r.seed.separation:.5f} m, "
          f"k_f = {r.seed_params.k_f:.5f}, k_r = {r.seed_params.k_r:.5f}   (seed: 0.05, 0.32, 1.00802, 0.97595)")
    f = r.least_squares
    print(f"least squares ({f.observations} ticks): r_L = {f.radius_left:.5f} +- {f.stderr_radius_left:.1e} m, "
          f"r_R = {f.radius_right:.5f} +- {f.stderr_radius_right:.1e} m, b = {f.separation:.5f} +- "
          f"{f.stderr_separation:.1e} m; rms residuals {f.rms_heading_residual:.1e} rad, "
          f"{f.rms_distance_residual:.1e} m per tick")
    for name, u in (("before", r.umbmark_before), ("after", r.umbmark_after)):
        print(f"UMBmark {name}: CW centre ({u.cw_centre[0]:+.4f}, {u.cw_centre[1]:+.4f}) m, CCW centre "
              f"({u.ccw_centre[0]:+.4f}, {u.ccw_centre[1]:+.4f}) m, E_max,syst = {u.e_max_syst:.4f} m, "
              f"E_b = {u.e_b:.5f}, E_d = {u.e_d:.5f}")
    print(f"\n{'method':<15}{'r_L m':>10}{'r_R m':>10}{'b m':>10}{'held-out end error':>21}{'heading':>10}")
    rows = (("nominal", RobotParams()), ("seed", r.seed_params), ("least squares", r.params),
            ("umbmark", r.umbmark_params))
    for name, p in rows:
        error, heading = r.held_out[name]
        print(f"{name:<15}{p.radius_left:>10.5f}{p.radius_right:>10.5f}{p.separation:>10.5f}"
              f"{error:>19.4f} m{heading:>8.4f} rad")
