"""`wheelmesh mission boxes --laps N`: the seed's Part 4, ten laps around the boxes.

Resets the robot and the odometry to the origin, marks the start, sends four goals per
lap (turn left, then drive 3.75 m, 2.9 m, 3.75 m, 2.9 m), shows progress, waits until the
controller is idle, marks the end, then prints the seed's Table 3 (initial and final pose, true and odometry) and
per-lap figures from the markers the controller recorded after each drive, and writes
`summary.json` (other tools read it: keep its fields stable).
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from shared.bus import Bus, RequestError
from shared.keys import Keys
from shared.kinematics import wrap_angle
from shared.lockstep import LockstepHold
from shared.messages import (
    ControllerStatus,
    Goal,
    GoalsReply,
    GoalsRequest,
    Marker,
    MarkerList,
    MarkRequest,
    Odometry,
    Pose2D,
    ResetReply,
    ResetRequest,
)
from shared.service import ConfigError, ServiceContext, add_service_arguments

SEED_LEGS = (3.75, 2.9, 3.75, 2.9)  # m, each after a 90-degree left turn
SETTLE_S = 0.5  # sim s after the last goal before the final pose is taken
START_LABEL, END_LABEL = "mission start", "mission end"
SEED_TABLE3 = {"true": Pose2D(x=-0.44, y=-0.29, theta=-0.31), "odom": Pose2D(x=-3.22, y=0.33, theta=1.43)}


def boxes_goals(laps: int) -> list[Goal]:
    """The seed's goals, as poses in the robot frame: (0, leg, pi/2) = turn left, drive."""
    return [
        Goal(x=0.0, y=leg, theta=math.pi / 2, label=f"lap {lap} leg {leg_index}")
        for lap in range(1, laps + 1)
        for leg_index, leg in enumerate(SEED_LEGS, 1)
    ]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    parser.add_argument("course", choices=("boxes",), help="boxes: the seed's rectangle around the boxes")
    parser.add_argument("--laps", type=int, default=10, help="laps around the boxes (default 10, as the seed)")
    parser.add_argument("--run-dir", type=Path, default=Path("."), help="where summary.json is written")
    parser.add_argument("--timeout", type=float, default=3600.0, help="wall seconds before giving up")
    parser.add_argument("--ready-timeout", type=float, default=60.0,
                        help="wall seconds to wait for the services to answer")


def run(args: argparse.Namespace) -> int:
    if not 1 <= args.laps <= 1000:
        raise ConfigError("--laps must be between 1 and 1000")
    with ServiceContext(args, "mission") as ctx:
        try:
            summary = BoxesMission(ctx.bus, ctx.keys, stop=ctx.stop).run(
                args.laps, timeout=args.timeout, ready_timeout=args.ready_timeout)
        except (TimeoutError, RequestError, RuntimeError) as exc:
            print(f"wheelmesh mission: error: {exc}", file=sys.stderr)
            return 1
    if summary is None:
        return 130
    write_summary(summary, args.run_dir)
    print_report(summary)
    return 0


def pose_dict(pose: Pose2D) -> dict[str, float]:
    return {"x": pose.x, "y": pose.y, "theta": pose.theta}


def pose_error(a: Pose2D, b: Pose2D) -> tuple[float, float]:
    return math.hypot(a.x - b.x, a.y - b.y), abs(wrap_angle(a.theta - b.theta))


@dataclass
class _Instant:
    stamp_ns: int
    true: Pose2D
    odom: Pose2D


class BoxesMission:
    def __init__(self, bus: Bus, keys: Keys, *, stop: threading.Event | None = None,
                 progress=lambda line: print(line, file=sys.stderr, flush=True)):
        self.bus = bus
        self.keys = keys
        self.stop = stop or threading.Event()
        self.progress = progress
        # Only the (sparse) controller status: the poses of the instants that matter come
        # from markers, so the mission adds no per-tick load to the mesh.
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.status: ControllerStatus | None = None
        bus.subscribe_to(keys.controller_status, ControllerStatus, self.inbox)

    def _drain(self, timeout: float = 0.05) -> None:
        try:
            event = self.inbox.get(timeout=timeout)
        except queue.Empty:
            return
        while True:
            if self.status is None or event.stamp_ns >= self.status.stamp_ns:
                self.status = event
            try:
                event = self.inbox.get_nowait()
            except queue.Empty:
                return

    def _wait(self, condition, what: str, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while not condition():
            if self.stop.is_set():
                return False
            if time.monotonic() > deadline:
                raise TimeoutError(f"mission: timed out after {timeout:g} s waiting for {what}")
            self._drain()
        return True

    def _instant_at(self, stamp_ns: int, label: str, timeout: float) -> _Instant | None:
        """A marker (true and odometry pose) of the tick at `stamp_ns`, once it has passed."""
        if not self._wait(lambda: self.status.stamp_ns >= stamp_ns, f"sim time {stamp_ns * 1e-9:.3f} s", timeout):
            return None
        marker = self.bus.request(self.keys.markers_mark, MarkRequest(stamp_ns=stamp_ns, label=label),
                                  Marker, timeout=10.0)
        if marker.odom is None or marker.truth is None:
            raise RuntimeError(f"the marker recorder has no {'odometry' if marker.odom is None else 'true'} pose")
        return _Instant(marker.stamp_ns, marker.truth, marker.odom)

    def _request(self, key: str, request, reply_type, ready_timeout: float):
        """A request that waits for its service to come up (as under docker compose)."""
        deadline = time.monotonic() + ready_timeout
        while True:
            try:
                return self.bus.request(key, request, reply_type, timeout=2.0)
            except RequestError as exc:
                if "no reply" not in str(exc) or time.monotonic() > deadline or self.stop.is_set():
                    raise
                time.sleep(0.25)

    def run(self, laps: int, *, timeout: float = 3600.0, ready_timeout: float = 60.0) -> dict | None:
        if not self._wait(lambda: self.status is not None, "the controller's status", ready_timeout):
            return None
        if self.status.current_action != "idle":
            raise RuntimeError("the controller is busy with other goals; wait for it or restart it")
        markers_before = len(self._request(self.keys.markers, None, MarkerList, ready_timeout).markers)
        goals = boxes_goals(laps)
        # Hold a lockstep sim at one tick while the world, the odometry and the goals are
        # set: the run then starts at the same instant whatever the requests' timing.
        with LockstepHold(self.bus, self.keys, "mission") as now_ns:
            self._request(self.keys.sim_reset, ResetRequest(fresh_physics=True), ResetReply, ready_timeout)
            self._request(self.keys.odom_reset, ResetRequest(), Odometry, ready_timeout)
            # Start once the odometry's reset has taken effect and the robot has settled.
            start_ns = now_ns + int(SETTLE_S * 1e9)
            reply = self.bus.request(self.keys.controller_goals, GoalsRequest(goals=goals, start_stamp_ns=start_ns),
                                     GoalsReply, timeout=10.0)
        target_total = reply.goals_total
        initial = self._instant_at(start_ns, START_LABEL, 60.0)
        if initial is None:
            return None
        wall_start, sim_start = time.monotonic(), initial.stamp_ns
        last_report = wall_start

        def done() -> bool:
            nonlocal last_report
            s = self.status
            if time.monotonic() - last_report > 1.0:
                last_report = time.monotonic()
                self._report_progress(s, target_total - len(goals), len(goals), wall_start, sim_start)
            return s.goals_done >= target_total and s.current_action == "idle"

        if not self._wait(done, f"{len(goals)} goals", timeout):
            return None
        final = self._instant_at(self.status.stamp_ns + int(SETTLE_S * 1e9), END_LABEL, 60.0)
        if final is None:
            return None
        wall = time.monotonic() - wall_start
        markers = [m for m in self.bus.request(self.keys.markers, None, MarkerList, timeout=5.0).markers[markers_before:]
                   if m.label not in (START_LABEL, END_LABEL)]
        return summarise(laps, initial, final, markers, self.status.mode, wall)

    def _report_progress(self, status: ControllerStatus, first_goal: int, goals: int,
                         wall_start: float, sim_start: int) -> None:
        done = status.goals_done - first_goal
        sim = (status.stamp_ns - sim_start) * 1e-9
        wall = time.monotonic() - wall_start
        lap = min(done // len(SEED_LEGS) + 1, goals // len(SEED_LEGS))
        self.progress(f"lap {lap}/{goals // len(SEED_LEGS)}  goals {done}/{goals}  "
                      f"sim {sim:7.1f} s  wall {wall:6.1f} s  x{sim / wall if wall > 0 else 0:5.1f} real time  "
                      f"{status.current_action}")


def summarise(laps: int, initial: _Instant, final: _Instant, markers: list[Marker], mode: str,
              wall_s: float) -> dict:
    start = initial.true
    lap_rows = []
    for marker in markers:
        if marker.label.endswith(f"leg {len(SEED_LEGS)}") and marker.odom and marker.truth:
            odom_error, heading_error = pose_error(marker.odom, marker.truth)
            from_start, _ = pose_error(marker.truth, start)
            lap_rows.append({
                "lap": int(marker.label.split()[1]),
                "sim_time_s": (marker.stamp_ns - initial.stamp_ns) * 1e-9,
                "true": pose_dict(marker.truth),
                "odom": pose_dict(marker.odom),
                "odom_error_m": odom_error,
                "odom_heading_error_rad": heading_error,
                "true_distance_from_start_m": from_start,
            })
    sim_s = (final.stamp_ns - initial.stamp_ns) * 1e-9
    odom_error, odom_heading_error = pose_error(final.odom, final.true)
    true_from_start, true_heading_from_start = pose_error(final.true, initial.true)
    path = laps * 2 * sum(SEED_LEGS[:2])
    return {
        "course": "boxes",
        "laps": lap_rows,
        "laps_requested": laps,
        "mode": mode,
        "initial": {"stamp_ns": initial.stamp_ns, "true": pose_dict(initial.true), "odom": pose_dict(initial.odom)},
        "final": {"stamp_ns": final.stamp_ns, "true": pose_dict(final.true), "odom": pose_dict(final.odom)},
        "closure": {
            "true_distance_from_start_m": true_from_start,
            "true_heading_from_start_rad": true_heading_from_start,
            "odom_error_m": odom_error,
            "odom_heading_error_rad": odom_heading_error,
            "path_length_m": path,
            "true_distance_from_start_percent_of_path": 100.0 * true_from_start / path,
            "odom_error_percent_of_path": 100.0 * odom_error / path,
        },
        "markers": len(markers),
        "sim_time_s": sim_s,
        "wall_time_s": wall_s,
        "realtime_factor": sim_s / wall_s if wall_s > 0 else None,
    }


def write_summary(summary: dict, run_dir: Path) -> Path:
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / "summary.json"
    path.write_text(json.dumps(summary, indent=2) + "\n")
    return path


def print_report(summary: dict) -> None:
    i, f, c = summary["initial"], summary["final"], summary["closure"]
    print(f"\nTable 3 - start and end poses after {summary['laps_requested']} laps ({summary['mode']})")
    print(f"{'pose':<9}{'x_real':>9}{'y_real':>9}{'th_real':>9}{'x_odom':>9}{'y_odom':>9}{'th_odom':>9}")
    for name, row in (("initial", i), ("final", f)):
        t, o = row["true"], row["odom"]
        print(f"{name:<9}{t['x']:>9.3f}{t['y']:>9.3f}{t['theta']:>9.3f}{o['x']:>9.3f}{o['y']:>9.3f}{o['theta']:>9.3f}")
    s = SEED_TABLE3
    print(f"{'seed':<9}{s['true'].x:>9.2f}{s['true'].y:>9.2f}{s['true'].theta:>9.2f}"
          f"{s['odom'].x:>9.2f}{s['odom'].y:>9.2f}{s['odom'].theta:>9.2f}")
    if summary["laps"]:
        print(f"\n{'lap':>4}{'sim s':>9}{'odom-true m':>13}{'odom-true rad':>15}{'true-start m':>14}")
        for lap in summary["laps"]:
            print(f"{lap['lap']:>4}{lap['sim_time_s']:>9.1f}{lap['odom_error_m']:>13.4f}"
                  f"{lap['odom_heading_error_rad']:>15.4f}{lap['true_distance_from_start_m']:>14.4f}")
    print(f"\nthe robot ended {c['true_distance_from_start_m']:.4f} m and "
          f"{math.degrees(c['true_heading_from_start_rad']):.2f} deg from its start "
          f"({c['true_distance_from_start_percent_of_path']:.2f} % of {c['path_length_m']:.1f} m; seed: 0.53 m)")
    print(f"odometry ended {c['odom_error_m']:.4f} m and {math.degrees(c['odom_heading_error_rad']):.2f} deg "
          f"from the truth ({c['odom_error_percent_of_path']:.2f} % of the path; seed: 2.85 m, 99.7 deg)")
    rtf = summary["realtime_factor"]
    print(f"{summary['sim_time_s']:.1f} s of sim time in {summary['wall_time_s']:.1f} s of wall time"
          f" (x{rtf:.1f} real time); {summary['markers']} markers")
