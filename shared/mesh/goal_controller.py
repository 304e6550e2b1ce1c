"""The controller's place in the mesh, for a closed-loop controller of your own: subclass
`GoalController` and write `steer(pose, start, goal)`; everything else the mesh and a
mission expect of a controller is done here (docs/nodes.md walks through it):

- goals in: it answers `controller/goals` (a `GoalsRequest`; one without goals is a
  question: what it has), and starts each goal at the first decision tick at or after
  the request's `start_stamp_ns`;
- lockstep: it joins as the participant `controller` and decides from the odometry of
  the very tick it decides at (the sim waits there for its promise, which covers the
  ticks ahead with their wheel rates): every `period` ticks while a goal runs, every tick
  while idle, so that a goal starts at the first tick of its stamp and the periods count
  from there (two runs then decide at the same ticks of their worlds, however many ticks
  the sim stepped before a mission held it);
- reports: a `controller/status` when its action changes, else every 0.5 s of sim time
  (a mission follows the goals and the time by it)
  and a `markers/mark` request at the end of each goal, labelled with the goal's label.

It keeps none of the built-in controller's recoveries (a restarted sim or odometry, a
stall, a lost odometry row): it waits. `(v, omega)` from `steer` become wheel rates by the
believed geometry (the sim's nominal one unless given), scaled down together to `max_rate` so the curvature stays.
"""

from __future__ import annotations

import argparse
import math
import threading
import time
from collections import deque

from shared.contract.keys import Keys
from shared.contract.messages import (
    MARK_REPLY_TIMEOUT_S,
    CommandSegment,
    ControllerStatus,
    Goal,
    GoalsReply,
    GoalsRequest,
    Marker,
    MarkRequest,
    Odometry,
    OdometryBatch,
    SimInfo,
    StateBatch,
    odometry_rows,
)
from shared.contract.params import ParamsError, load_params
from shared.core.goal_executor import CLOSED_LOOP, DEFAULT_CONTROL_PERIOD_TICKS, MODES
from shared.core.kinematics import WheelGeometry, limited_wheel_rates, wrap_angle
from shared.core.limits import WheelLimits
from shared.core.timebase import Timebase
from shared.mesh.bus import Answer, Bus
from shared.mesh.lockstep import LockstepParticipant
from shared.mesh.node import ConfigError, Node

Pose = tuple[float, float, float]  # x, y (m), theta (rad) in the odometry's frame
KEPT_ODOMETRY_ROWS = 600  # rows kept by stamp: a decision's row may arrive before its turn
STATUS_EVERY_NS = 500_000_000  # sim time between statuses that say nothing new (a mission waits on their stamps)


def add_controller_arguments(parser: argparse.ArgumentParser) -> None:
    """The built-in controller's own flags, which `wheelmesh up --replace controller=CMD`
    passes on (with the flags every service takes: see `node_main`)."""
    parser.add_argument("--mode", dest="control_mode", choices=MODES, default=CLOSED_LOOP,
                        help="closed-loop only: this controller steers on odometry")
    parser.add_argument("--params", metavar="FILE.toml|PRESET", default=None,
                        help="the believed geometry: a calibration file, 'nominal' or 'seed' (default: the sim's)")
    parser.add_argument("--control-period", type=int, default=6, metavar="TICKS", help="ticks per decision")


def controller_settings(args: argparse.Namespace) -> dict:
    """`GoalController`'s keyword arguments from those flags, checked."""
    if args.control_mode != CLOSED_LOOP:
        raise ConfigError(f"--mode {args.control_mode}: this controller steers on odometry (closed-loop only)")
    if not 1 <= args.control_period <= 600:
        raise ConfigError("--control-period must be between 1 and 600 ticks")
    try:
        geometry = None if args.params is None else load_params(args.params).geometry
    except ParamsError as exc:
        raise ConfigError(str(exc)) from exc
    return {"period": args.control_period, "geometry": geometry}


def goal_target(start: Pose, goal: Goal) -> Pose:
    """Where `goal` (in the robot's frame at `start`) lies in the odometry's frame."""
    x, y, theta = start
    return (x + goal.x * math.cos(theta) - goal.y * math.sin(theta),
            y + goal.x * math.sin(theta) + goal.y * math.cos(theta), wrap_angle(theta + goal.theta))


class GoalController(Node):
    """A closed-loop controller in the built-in one's place; see the module docstring."""

    mode = "closed-loop"  # what its status says

    def __init__(self, bus: Bus, keys: Keys, stop: threading.Event, *, period: int = DEFAULT_CONTROL_PERIOD_TICKS,
                 geometry: WheelGeometry | None = None, max_rate: float = WheelLimits.max_rate):
        """`geometry`: the believed one (e.g. a calibration's); default the sim's nominal."""
        super().__init__("controller", bus, keys, stop)
        info = bus.request_when_answering(keys.sim_info, None, SimInfo, timeout=60.0)
        self.timebase = Timebase(info.physics_hz, info.control_hz)
        nominal = info.nominal
        self.geometry = geometry or WheelGeometry(nominal.radius, nominal.radius, nominal.separation)
        self.period, self.max_rate = period, max_rate
        self.waiting: deque[tuple[Goal, int]] = deque()  # (goal, not before this stamp)
        self.goal: Goal | None = None
        self.start: Pose | None = None  # the odometry pose the current goal started at
        self.goals_done = self.goals_total = 0
        self.odometry: dict[int, Odometry] = {}  # recent rows by stamp
        self.next_tick: int | None = None  # the next tick to decide at
        self.sim_tick = -1  # the newest tick the sim has published
        self.instance = time.time_ns()  # this process: a mission sees a restart by it
        self.status_pub = bus.publisher(keys.controller_status)
        self.reported: tuple[tuple, int] = ((), -STATUS_EVERY_NS)  # what the last status said, and when
        self.on(Answer, self._on_mark_answer)
        self.subscribe(keys.state, StateBatch, self._on_state)
        self.subscribe(keys.odom_batch, OdometryBatch, self._on_odometry)
        self.serve(keys.controller_goals, GoalsRequest, self._on_goals)
        self.serve_stats()
        self.lockstep = LockstepParticipant(bus, keys, "controller")

    def steer(self, pose: Pose, start: Pose, goal: Goal) -> tuple[float, float] | None:
        """The body's forward speed (m/s) and yaw rate (rad/s) for the next period, at
        odometry `pose`, for `goal` begun at `start`; None once the goal is reached."""
        raise NotImplementedError

    # -- what comes in -----------------------------------------------------------------------

    def _on_state(self, batch: StateBatch) -> None:
        if batch.tick[-1] <= self.sim_tick:
            self.lockstep.answer_repeat()  # a sim that publishes a tick again is still waiting for us
            return
        self.sim_tick = batch.tick[-1]
        if self.next_tick is None:
            self.next_tick = self.sim_tick  # the first tick we may still decide

    def _on_odometry(self, batch: OdometryBatch) -> None:
        for row in odometry_rows(batch):
            self.odometry[row.stamp_ns] = row
        while len(self.odometry) > KEPT_ODOMETRY_ROWS:
            del self.odometry[min(self.odometry)]

    def _on_goals(self, request: GoalsRequest) -> GoalsReply:
        self.waiting.extend((goal, request.start_stamp_ns) for goal in request.goals)
        self.goals_total += len(request.goals)
        return GoalsReply(accepted=len(request.goals), queue_length=len(self.waiting), goals_total=self.goals_total,
                          instance=self.instance)

    def _on_mark_answer(self, answer: Answer) -> None:
        if answer.error is not None:
            self.log.warning("marker %r not recorded: %s", answer.tag, answer.error)

    # -- deciding ----------------------------------------------------------------------------

    def after_event(self) -> None:
        """Decide at `next_tick` once the sim is there (it waits for us), with the odometry
        of that tick when a goal needs it (an idle controller needs none)."""
        while self.next_tick is not None and self.sim_tick >= self.next_tick:
            stamp = self.timebase.tick_stamp_ns(self.next_tick)
            row = self.odometry.get(stamp)
            if row is None and (self.goal is not None or (self.waiting and self.waiting[0][1] <= stamp)):
                return  # on its way
            self.next_tick += self._decide(self.next_tick, None if row is None else (row.x, row.y, row.theta))

    def _decide(self, tick: int, pose: Pose | None) -> int:
        """The wheel rates from `tick` on, promised; how many ticks the promise covers."""
        stamp = self.timebase.tick_stamp_ns(tick)
        v = omega = 0.0
        while True:
            if self.goal is None and self.waiting and self.waiting[0][1] <= stamp:
                self.goal, self.start = self.waiting.popleft()[0], pose
            if self.goal is None:
                break
            twist = self.steer(pose, self.start, self.goal)
            if twist is not None:
                v, omega = twist
                break
            self.goals_done += 1
            self.bus.request_async(self.keys.markers_mark, MarkRequest(stamp_ns=stamp, label=self.goal.label),
                                   Marker, self.inbox, self.goal.label, timeout=MARK_REPLY_TIMEOUT_S)
            self.goal = None
        left, right = limited_wheel_rates(self.geometry, v, omega, self.max_rate)
        ticks = 1 if self.goal is None else self.period
        self.lockstep.promise(self.timebase.tick_stamp_ns(tick + ticks),
                              [CommandSegment(start_ns=stamp, left=left, right=right)])
        action = "idle" if self.goal is None else f"goal {self.goal.label or self.goals_done}"
        if (action, self.goals_total) != self.reported[0] or stamp - self.reported[1] >= STATUS_EVERY_NS:
            self.reported = ((action, self.goals_total), stamp)
            self.status_pub.put(ControllerStatus(
                stamp_ns=stamp, mode=self.mode, queue_length=len(self.waiting), current_action=action,
                goals_done=self.goals_done, goals_total=self.goals_total, actions_done=self.goals_done,
                left=left, right=right, instance=self.instance))
        return ticks
