"""The seed's Part 4 as a mesh client: the laps around the boxes behind `wheelmesh mission
boxes`, `demo` and `bench`.

Resets the robot and the odometry to the origin, marks the start, sends four goals per
lap (turn left, then drive 3.75 m, 2.9 m, 3.75 m, 2.9 m), shows progress, waits until the
controller is idle, marks the end, and sums the mission up (shared/contract/summary.py)
from the markers the controller recorded after each drive; `print_report` prints the
seed's Table 3 (initial and final pose, true and odometry) and the per-lap figures.

What it knows of the mesh as it runs (the controller's status and presence, the
simulators') is mission_watch.py's; a controller that goes away mid-mission is
mission_recovery.py's (the goals left sent again to its replacement).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import msgspec

from services.tools.mission_recovery import ControllerRecovery
from services.tools.mission_watch import ControllerLost, MissionWatch
from shared.contract.course import LAP_LEGS, StartPose, lap_goals
from shared.contract.keys import Keys
from shared.contract.messages import (
    MARK_REPLY_TIMEOUT_S,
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
    SimInfo,
)
from shared.contract.summary import FleetSummary, Instant, MissionSummary, missing_markers, summarise
from shared.mesh.bus import Bus
from shared.mesh.lockstep import LockstepHold
from shared.mesh.node import ConfigError
from shared.mesh.session import Interrupted

SETTLE_S = 0.5  # sim s after the last goal before the final pose is taken
LAP_SIM_S = 140.0  # sim s of one lap, closed loop (the longer mode: 136 s measured)
SLOWEST_FAST_FACTOR = 5.0  # the slowest real-time factor "as fast as possible" is expected to reach
START_UP_S = 120.0
MARKERS_TIMEOUT_S = 30.0  # wall s the mission waits for the marker of every drive
START_LABEL, END_LABEL = "mission start", "mission end"
ORIGIN = StartPose(0.0, 0.0, 0.0, 0)  # the seed's start
SEED_TABLE3 = {"true": Pose2D(x=-0.44, y=-0.29, theta=-0.31), "odom": Pose2D(x=-3.22, y=0.33, theta=1.43)}


def add_mission_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of the laps, shared by `wheelmesh mission boxes` and `wheelmesh demo`."""
    parser.add_argument("--laps", type=int, default=10, help="laps around the boxes (default 10, as the seed)")
    parser.add_argument("--timeout", type=float, default=None,
                        help="wall seconds for the goals before giving up (default: from the laps and the sim's "
                             "pace, e.g. 400 s for 10 laps as fast as possible, 1520 s for 10 laps in real time)")


def check_mission_arguments(args: argparse.Namespace) -> None:
    if not 1 <= args.laps <= 1000:
        raise ConfigError("--laps must be between 1 and 1000")
    if args.timeout is not None and not args.timeout > 0:
        raise ConfigError("--timeout must be a positive number of seconds")


@dataclass(frozen=True)
class MissionPlan:
    """What a mission drives, built once before the world is held: its laps and goals, the
    wall time they may take, how long a service may take to answer, and how many markers
    were there before (the mission's own come after them)."""

    laps: int
    goals: list[Goal]
    timeout_s: float
    ready_timeout_s: float
    markers_before: int


@dataclass(frozen=True)
class MissionStart:
    """How the goals went out, in the held tick: the stamp they start at, the controller's
    reply, and the odometry pose they were chained from."""

    start_ns: int
    reply: GoalsReply
    odom_start: tuple[float, float, float]


class BoxesMission:
    """Drives the laps over `bus`; it stops waiting as soon as `bus.stop` is set. Its
    phases (`prepare`, then held `place` and `hand_goals`, then `drive`) pass the plan on,
    so a fleet's missions can be set up together in one held tick (fleet_mission.py)."""

    def __init__(self, bus: Bus, keys: Keys, *, progress=lambda line: print(line, file=sys.stderr, flush=True),
                 start: StartPose = ORIGIN):
        """`start`: where the robot starts and the leg it drives first (a fleet's robots
        start at different corners)."""
        self.bus = bus
        self.keys = keys
        self.progress = progress
        self.start = start
        self.watch = MissionWatch(bus, keys, say=progress)
        self.recovery = ControllerRecovery(bus, keys, self.watch, progress, self._request, self._mark)

    def run(self, laps: int, *, timeout: float | None = None, ready_timeout: float = 60.0) -> MissionSummary | None:
        """The mission's figures; None if `bus.stop` was set first. `timeout`: wall s for
        the goals (default: from the mission's length and the sim's pace, `expected_wall_s`)."""
        try:
            plan = self.prepare(laps, timeout, ready_timeout)
            # Hold a lockstep sim at one tick while the world, the odometry and the goals are
            # set: the run then starts at the same instant whatever the requests' timing.
            with LockstepHold(self.bus, self.keys, "mission") as now_ns:
                world_ns = self.place(plan, now_ns, fresh_world=True)
                started = self.hand_goals(plan, world_ns)
            return self.drive(plan, started)
        except Interrupted as exc:
            self.progress(str(exc))
            return None

    def prepare(self, laps: int, timeout: float | None, ready_timeout: float) -> MissionPlan:
        """Before the hold: the controller is there and idle, the markers counted, the goals made."""
        watch = self.watch
        watch.wait(lambda: watch.status is not None, "the controller's status", ready_timeout)
        if watch.status.current_action != "idle":
            raise RuntimeError("the controller is busy with other goals; wait for it or restart it")
        markers_before = len(self._request(self.keys.markers, None, MarkerList, ready_timeout).markers)
        if timeout is None:
            info = self._request(self.keys.sim_info, None, SimInfo, ready_timeout)
            timeout = expected_wall_s(laps, info.realtime_factor)
        return MissionPlan(laps=laps, goals=lap_goals(laps, self.start.first_leg), timeout_s=timeout,
                           ready_timeout_s=ready_timeout, markers_before=markers_before)

    def place(self, plan: MissionPlan, now_ns: int, *, fresh_world: bool) -> int:
        """Held: the robot at its start (in a fresh world: every robot at its start, every
        encoder at zero); the stamp everything counts from."""
        # One id for every attempt: a reset whose reply came late is applied once.
        reset = self._request(self.keys.sim_reset, ResetRequest(x=self.start.x, y=self.start.y, theta=self.start.theta,
                                                                fresh_physics=fresh_world, request_id=uuid.uuid4().hex),
                              ResetReply, plan.ready_timeout_s)
        # Everything counts from the tick the new world started at: the sim may have
        # stepped a few ticks before it saw the hold (a busy sim at 100x real time).
        return max(now_ns, reset.stamp_ns)

    def hand_goals(self, plan: MissionPlan, world_ns: int) -> MissionStart:
        """Held: the odometry reset to the start from `world_ns` on, the goals sent to start
        once it has taken effect and the robot has settled."""
        # From `world_ns` on: whatever of the old world is still on its way is not counted.
        odom = self._request(self.keys.odom_reset, ResetRequest(x=self.start.x, y=self.start.y, theta=self.start.theta,
                                                                after_stamp_ns=world_ns),
                             Odometry, plan.ready_timeout_s)
        start_ns = world_ns + int(SETTLE_S * 1e9)
        reply = self.bus.request(self.keys.controller_goals, GoalsRequest(goals=plan.goals, start_stamp_ns=start_ns),
                                 GoalsReply, timeout=10.0)
        return MissionStart(start_ns=start_ns, reply=reply, odom_start=(odom.x, odom.y, odom.theta))

    def drive(self, plan: MissionPlan, started: MissionStart) -> MissionSummary:
        """After the hold: follow the goals to the end (sending them again to a controller
        that restarted), then the figures."""
        watch, goals = self.watch, plan.goals
        watch.controller_present = True  # it answered: from now on its going away counts
        watch.hand([goal.label for goal in goals], started.reply)
        initial = self._instant_at(started.start_ns, START_LABEL, 60.0)
        wall_start, sim_start = time.monotonic(), initial.stamp_ns
        last_report = wall_start
        sent, reply_now = len(goals), started.reply

        def done() -> bool:
            nonlocal last_report
            s = watch.status
            if s.aborted and s.instance == reply_now.instance:
                raise RuntimeError(f"the controller aborted the mission: {s.aborted}")
            if time.monotonic() - last_report > 1.0:
                last_report = time.monotonic()
                # Goals done before this controller got them, and by it since.
                done_goals = len(goals) - sent + s.goals_done - (reply_now.goals_total - sent)
                self._report_progress(s, done_goals, len(goals), wall_start, sim_start)
            return (s.instance == reply_now.instance and s.goals_done >= reply_now.goals_total
                    and s.current_action == "idle")

        while True:
            try:
                watch.wait(done, f"{len(goals)} goals", plan.timeout_s, controller_needed=True)
                break
            except ControllerLost:
                resent = self.recovery.resend(goals, started.odom_start, plan.markers_before, reply_now.instance)
                if resent is not None:
                    sent, reply_now = resent
        # From the tick the last goal ended, not from the newest status: the statuses that
        # follow it (every 0.5 s of sim time while idle) can arrive with it in one drain
        # under load, and a robot at rest still creeps in PyBullet (micrometres over a
        # second), so a later end instant is not bit-identical.
        ended_ns = watch.finished.get(goals[-1].label, watch.status.stamp_ns)
        final = self._instant_at(ended_ns + int(SETTLE_S * 1e9), END_LABEL, 60.0)
        wall = time.monotonic() - wall_start
        recorded = self._drive_markers(goals, plan.markers_before)
        markers = [m for m in recorded if m.label not in (START_LABEL, END_LABEL)]
        summary = summarise(plan.laps, initial, final, markers, watch.status.mode, wall)
        missing = [goal.label for goal in goals if goal.label not in {m.label for m in recorded}]
        return msgspec.structs.replace(summary, robot=self.keys.robot, start_leg=self.start.first_leg,
                                       markers_missing=missing)

    def _instant_at(self, stamp_ns: int, label: str, timeout: float) -> Instant:
        """A marker (true and odometry pose) of the tick at `stamp_ns`, once it has passed."""
        self.watch.wait(lambda: self.watch.status.stamp_ns >= stamp_ns, f"sim time {stamp_ns * 1e-9:.3f} s", timeout)
        marker = self._mark(stamp_ns, label)
        if marker.odom is None or marker.truth is None:
            raise RuntimeError(f"the marker recorder has no {'odometry' if marker.odom is None else 'true'} pose")
        return Instant(stamp_ns=marker.stamp_ns, true=marker.truth, odom=marker.odom)

    def _request(self, key: str, request, reply_type, ready_timeout: float):
        """A request that waits for its service to come up (as under docker compose)."""
        return self.bus.request_when_answering(key, request, reply_type, timeout=ready_timeout)

    def _mark(self, stamp_ns: int, label: str) -> Marker:
        """A marker, asked again while the marker recorder does not answer (restarting); it
        keeps one marker per stamp and label, so a request that went through twice counts
        once. A reply can take as long as the recorder waits for the poses of the stamp."""
        return self.bus.request_when_answering(self.keys.markers_mark, MarkRequest(stamp_ns=stamp_ns, label=label),
                                               Marker, timeout=60.0, attempt_timeout=MARK_REPLY_TIMEOUT_S)

    def _drive_markers(self, goals: list, markers_before: int) -> list[Marker]:
        """The markers of this mission, once every drive has one (a marker recorder or an
        odometry that was restarted can still be catching up); after MARKERS_TIMEOUT_S
        what there is (the summary names what is missing)."""
        deadline = time.monotonic() + MARKERS_TIMEOUT_S
        while True:
            recorded = self._request(self.keys.markers, None, MarkerList, MARKERS_TIMEOUT_S).markers[markers_before:]
            missing = {goal.label for goal in goals} - {m.label for m in recorded}
            if not missing:
                return recorded
            if time.monotonic() > deadline:
                return recorded
            if self.bus.stop.wait(0.1):
                raise Interrupted("mission: stopped while waiting for the markers")

    def _report_progress(self, status: ControllerStatus, done: int, goals: int,
                         wall_start: float, sim_start: int) -> None:
        sim = (status.stamp_ns - sim_start) * 1e-9
        wall = time.monotonic() - wall_start
        lap = min(done // len(LAP_LEGS) + 1, goals // len(LAP_LEGS))
        self.progress(f"lap {lap}/{goals // len(LAP_LEGS)}  goals {done}/{goals}  "
                      f"sim {sim:7.1f} s  wall {wall:6.1f} s  x{sim / wall if wall > 0 else 0:5.1f} real time  "
                      f"{status.current_action}")



def incomplete_mission(summary: MissionSummary | FleetSummary, path: Path) -> str | None:
    """The error a mission whose drives lack markers ends with (None if whole): the marks of
    a controller that never reached the marker recorder are lost, and exit 0 would hide it."""
    missing = missing_markers(summary)
    if not missing:
        return None
    return (f"no marker for {len(missing)} drive(s) after {MARKERS_TIMEOUT_S:g} s: {', '.join(missing)}; "
            f"the marker recorder never recorded them ({path} has the rest of the mission)")


def expected_wall_s(laps: int, realtime_factor: float) -> float:
    """A generous bound on the wall time of `laps` laps: the sim time of a closed-loop lap
    at the sim's pace, or at SLOWEST_FAST_FACTOR when it runs as fast as it can (10 laps
    run at x60-x110 on 2 cores), plus start-up; a stalled goal is aborted long before."""
    factor = realtime_factor if realtime_factor > 0 else SLOWEST_FAST_FACTOR
    return START_UP_S + laps * LAP_SIM_S / factor


def print_report(summary: MissionSummary, *, name_robot: bool = False) -> None:
    """The seed's Table 3, the per-lap figures and the closure; `name_robot`: one robot of a fleet."""
    c = summary.closure
    robot = f"robot {summary.robot} (first leg {summary.start_leg + 1}), " if name_robot else ""
    print(f"\nTable 3 - {robot}start and end poses after {summary.laps_requested} laps ({summary.mode})")
    print(f"{'pose':<9}{'x_real':>9}{'y_real':>9}{'th_real':>9}{'x_odom':>9}{'y_odom':>9}{'th_odom':>9}")
    for name, row in (("initial", summary.initial), ("final", summary.final)):
        t, o = row.true, row.odom
        print(f"{name:<9}{t.x:>9.3f}{t.y:>9.3f}{t.theta:>9.3f}{o.x:>9.3f}{o.y:>9.3f}{o.theta:>9.3f}")
    if summary.start_leg == 0:  # the seed started at the origin
        s = SEED_TABLE3
        print(f"{'seed':<9}{s['true'].x:>9.2f}{s['true'].y:>9.2f}{s['true'].theta:>9.2f}"
              f"{s['odom'].x:>9.2f}{s['odom'].y:>9.2f}{s['odom'].theta:>9.2f}")
    if summary.laps:
        print(f"\n{'lap':>4}{'sim s':>9}{'odom-true m':>13}{'odom-true rad':>15}{'true-start m':>14}")
        for lap in summary.laps:
            print(f"{lap.lap:>4}{lap.sim_time_s:>9.1f}{lap.odom_error_m:>13.4f}"
                  f"{lap.odom_heading_error_rad:>15.4f}{lap.true_distance_from_start_m:>14.4f}")
    print(f"\nthe robot ended {c.true_distance_from_start_m:.4f} m and "
          f"{math.degrees(c.true_heading_from_start_rad):.2f} deg from its start "
          f"({c.true_distance_from_start_percent_of_path:.2f} % of {c.path_length_m:.1f} m; seed: 0.53 m)")
    print(f"odometry ended {c.odom_error_m:.4f} m and {math.degrees(c.odom_heading_error_rad):.2f} deg "
          f"from the truth ({c.odom_error_percent_of_path:.2f} % of the path; seed: 2.85 m, 99.7 deg)")
    rtf = summary.realtime_factor
    print(f"{summary.sim_time_s:.1f} s of sim time in {summary.wall_time_s:.1f} s of wall time"
          f" (x{rtf:.1f} real time); {summary.markers} markers")
