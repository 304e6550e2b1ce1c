"""`wheelmesh controller`: goals in; wheel rates for the coming ticks out, as promises.

It follows the sim's time in the `state` batches and asks the GoalExecutor
(shared/core/goal_executor.py) for the wheel rates of the ticks ahead, then publishes
them as stamped segments with a lockstep promise (`@lockstep/horizon/controller`): the
sim steps freely up to the promise and looks the rates up by stamp. How far it promises:
- open loop (the seed's timed actions): whole actions, up to OPEN_LOOP_LOOKAHEAD_TICKS,
  since nothing it will learn changes them;
- closed loop: one control period (`--control-period` ticks), computed from the odometry
  at the start of the previous period (one period of latency, as on a real robot);
- idle: one tick at a time, so a goal starts at its stamp whatever the timing.
What it decides ahead it reports when the sim gets there: `controller/status` (on
change, else twice a sim second) and, after each FORWARD, a `markers/mark` request, as
the seed's controller called `/mark_position`. Goals arrive on `controller/goals`.
A mark request never blocks the loop (the sim waits for our promises): it is sent
without waiting, and one that fails (the marker recorder restarting) is sent again
until MARK_GIVE_UP_S; the recorder keeps one marker per stamp and label, so a mark
sent twice is recorded once.
"""

from __future__ import annotations

import argparse
import threading
import time
from collections import deque

from shared.contract.keys import Keys
from shared.contract.messages import (
    MARK_REPLY_TIMEOUT_S,
    CommandSegment,
    ControllerStatus,
    GoalsReply,
    GoalsRequest,
    Marker,
    MarkRequest,
    OdometryBatch,
    SimInfo,
    StateBatch,
)
from shared.contract.params import ParamsError, load_params
from shared.core.goal_executor import (
    CLOSED_LOOP,
    CLOSED_LOOP_GAIN_RANGES,
    DEFAULT_CONTROL_PERIOD_TICKS,
    MODES,
    OPEN_LOOP,
    ClosedLoopGains,
    GoalExecutor,
)
from shared.core.history import StampedHistory
from shared.core.inverse_kinematics import DRIVE_WHEEL_SPEED, ROTATE_WHEEL_SPEED, GoalError, validate_goal
from shared.core.stall import DEFAULT_STALL_TIMEOUT_S, StallWatch
from shared.core.timebase import Timebase
from shared.mesh.batch_history import fetch_history
from shared.mesh.bus import Answer, BadRequest, Bus, RequestError
from shared.mesh.lockstep import LockstepParticipant
from shared.mesh.node import ConfigError, Node, ServiceContext, add_service_arguments
from shared.mesh.odometry_resume import OdometryStateKeeper
from shared.mesh.sim_epoch import EpochCheck

Pose = tuple[float, float, float]  # x, y, theta of an odometry row

MAX_GOALS_PER_REQUEST = 10_000
ODOM_RECOVER_AFTER_S = 0.5  # wall s without the odometry row a plan needs: then ask for it, and hold the world
ODOM_HOLD_EVERY_S = 0.5  # wall s between repeats of the hold (a pause sent as a link came up can be lost)
RECENT_ODOM = 600  # odometry rows kept by stamp (10 s at 60 Hz)
STATUS_PERIOD_NS = 500_000_000  # sim time between status messages when nothing changes
OPEN_LOOP_LOOKAHEAD_TICKS = 600  # the furthest an open-loop promise reaches (10 s at 60 Hz)
MAX_TICK_JUMP = 3600  # ticks (60 s): a state batch further ahead than this is refused
MARK_RETRY_S = 1.0  # wall s before a failed mark request is sent again
MARK_GIVE_UP_S = 120.0  # wall s after its first attempt a mark is given up (logged)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser, zenoh_mode_flag=False)  # --mode is ours; Zenoh's is --zenoh-mode
    parser.add_argument("--mode", dest="control_mode", choices=MODES, default=OPEN_LOOP,
                        help="open-loop: the seed's timed actions; closed-loop: steer on odometry")
    parser.add_argument("--params", metavar="FILE.toml|PRESET", default=None,
                        help="believed geometry and gains k_f, k_r: a calibration file, 'nominal' or 'seed'")
    parser.add_argument("--drive-wheel-speed", type=float, default=DRIVE_WHEEL_SPEED, help="rad/s")
    parser.add_argument("--rotate-wheel-speed", type=float, default=ROTATE_WHEEL_SPEED, help="rad/s")
    parser.add_argument("--no-markers", action="store_true", help="do not call markers/mark after each FORWARD")
    parser.add_argument("--stall-timeout", type=float, default=DEFAULT_STALL_TIMEOUT_S, metavar="SIM_S",
                        help="closed loop: abort the goals when one makes no progress for this long "
                             f"(default {DEFAULT_STALL_TIMEOUT_S:g} s of sim time; 0: never)")
    parser.add_argument("--closed-loop-gain", action="append", default=[], metavar="NAME=VALUE",
                        help="closed loop: one of its gains, repeatable ("
                             + ", ".join(f"{name} {getattr(ClosedLoopGains(), name):g}"
                                         for name in CLOSED_LOOP_GAIN_RANGES) + ")")
    parser.add_argument("--control-period", type=int, default=DEFAULT_CONTROL_PERIOD_TICKS, metavar="TICKS",
                        help="closed loop: ticks per control period, also its latency (default "
                             f"{DEFAULT_CONTROL_PERIOD_TICKS}; 1: every tick, on the previous tick's odometry)")


def run(args: argparse.Namespace) -> int:
    try:
        params = load_params(args.params)
    except ParamsError as exc:
        raise ConfigError(str(exc)) from exc
    for flag in ("drive_wheel_speed", "rotate_wheel_speed"):
        if not 0 < getattr(args, flag) <= 50:
            raise ConfigError(f"--{flag.replace('_', '-')} must be in (0, 50] rad/s")
    if not 1 <= args.control_period <= 600:
        raise ConfigError("--control-period must be between 1 and 600 ticks")
    if not 0 <= args.stall_timeout <= 3600:
        raise ConfigError("--stall-timeout must be between 0 (never) and 3600 s")
    executor = GoalExecutor(params.geometry, k_f=params.k_f, k_r=params.k_r, mode=args.control_mode,
                            drive_wheel_speed=args.drive_wheel_speed, rotate_wheel_speed=args.rotate_wheel_speed,
                            gains=_closed_loop_gains(args.closed_loop_gain))
    with ServiceContext(args, "controller") as ctx:
        ControllerService(ctx.bus, ctx.keys, ctx.stop, executor, mark=not args.no_markers,
                          control_period=args.control_period, stall_timeout_s=args.stall_timeout).run()
    return 0


def _closed_loop_gains(settings: list[str]) -> ClosedLoopGains:
    """`--closed-loop-gain NAME=VALUE`s over the defaults; ConfigError (one line) if one is bad."""
    values: dict[str, float] = {}
    for setting in settings:
        name, equals, text = setting.partition("=")
        try:
            if not equals:
                raise ValueError
            values[name.strip()] = float(text)
        except ValueError:
            raise ConfigError(f"--closed-loop-gain {setting!r}: expected NAME=VALUE, e.g. speed_gain=1.5") from None
    try:
        return ClosedLoopGains().replaced(values)
    except ValueError as exc:
        raise ConfigError(f"--closed-loop-gain: {exc}") from None


class ControllerService(Node):
    def __init__(self, bus: Bus, keys: Keys, stop: threading.Event, executor: GoalExecutor, *, mark: bool = True,
                 control_period: int = DEFAULT_CONTROL_PERIOD_TICKS,
                 stall_timeout_s: float = DEFAULT_STALL_TIMEOUT_S):
        super().__init__("controller", bus, keys, stop)
        self.executor = executor
        self.mark = mark
        self.control_period = control_period
        self.timebase: Timebase | None = None  # from sim/info, with the first batch
        self.epoch: int | None = None  # the sim run we follow (StateBatch.epoch)
        self.sim_tick = -1  # the newest tick the sim has published
        self.state_tick = -1  # the newest tick of a `state` batch (a batch not newer: the sim published it again)
        self.sim_stamp_ns = -1
        self.next_tick: int | None = None  # the first tick not promised yet
        # The odometry's poses (x, y, theta) by stamp: what a plan reads of a row.
        self.odom: StampedHistory[Pose] = StampedHistory(RECENT_ODOM)
        self.newest_odom: tuple[int, Pose] | None = None  # (stamp, pose) of the newest row
        self.first_odom_ns: int | None = None  # the oldest row received (rows before it: we joined later)
        self.waiting_since: float | None = None  # wall time a closed-loop plan began to wait for odometry
        self.next_recovery = 0.0  # wall time of the next look for the odometry / repeat of the hold
        self.holding = False  # the world is held until the odometry comes
        self.reports: deque[tuple[int, object]] = deque()  # (stamp, ControllerStatus | Finished) not yet due
        self.last_status_state: tuple | None = None
        self.last_status_ns = 0
        self.status_pub = bus.publisher(keys.controller_status)
        self.instance = time.time_ns()  # this process (a restarted controller has lost its goals)
        self.stall = StallWatch(int(stall_timeout_s * 1e9)) if stall_timeout_s > 0 else None
        self.contacts: list[str] = []  # what touched the robot at the newest tick
        self.aborted = ""  # why the last goals were dropped
        self.mark_retries: list[tuple[float, MarkRequest, float]] = []  # (due, request, first attempt), wall s
        self.on(Answer, self._on_mark_answer)
        # A closed loop asks to be woken at the stamps it plans from (`wake_ns`): the sim
        # then sends those rows at once on `@lockstep/state` to the odometry, the odometry
        # their poses on `@lockstep/odom` to us, and `state` and `odom/batch` come at batch
        # rate. The woken rows themselves are not followed here: the pose of a stamp says
        # the sim is there, and a delivery costs its receiver 105-160 us of CPU on 2
        # virtual cores (docs/results.md, "What one delivery costs").
        self.epochs = EpochCheck(bus, keys)  # a new epoch is checked before the goals are dropped for it
        self.subscribe(keys.state, StateBatch, self._on_state)
        self.odometry_state = OdometryStateKeeper()
        self.subscribe(keys.odom_batch, OdometryBatch, self._on_odometry)
        self.subscribe(keys.lockstep_odom, OdometryBatch, self._on_odometry)
        self.serve(keys.controller_goals, GoalsRequest, self._on_goals)
        self.serve_read(keys.odom_resume, None, self.odometry_state.answer)
        self.serve_stats()
        self.lockstep = LockstepParticipant(bus, keys, "controller")
        self.log.info("mode %s, k_f %.5f, k_r %.5f%s", executor.mode, executor.k_f, executor.k_r,
                      f", control period {control_period} tick(s)" if executor.mode == CLOSED_LOOP else "")

    # -- what the sim and the odometry say ---------------------------------------------------

    def _on_state(self, batch: StateBatch) -> None:
        if batch.epoch != self.epoch:
            if self.epoch is not None and not self.epochs.confirmed(batch.epoch):
                # A claim that the sim restarted that no simulator answers for: the goals stay.
                self.bus.count_malformed("state (unconfirmed epoch)", f"epoch {batch.epoch}: no simulator answers "
                                         f"for it (following {self.epoch})")
                return
            self.state_tick = -1
        repeated = batch.tick[-1] <= self.state_tick
        self.state_tick = max(self.state_tick, batch.tick[-1])
        self._follow_state(batch, repeated=repeated)

    def _follow_state(self, batch: StateBatch, *, repeated: bool) -> None:
        """Where the sim is, from a `state` batch; `repeated`: the sim published a tick
        again (it waits on us: our promise goes out again)."""
        if batch.epoch != self.epoch:
            self._follow_new_sim(batch.epoch)
        elif self.sim_tick >= 0 and batch.tick[0] > self.sim_tick + MAX_TICK_JUMP:
            # Ticks come one after the other: this is no state of our sim's run.
            self.bus.count_malformed("state (tick jump)", f"tick {batch.tick[0]} after {self.sim_tick}: skipped")
            return
        if self.timebase is None:
            try:
                info = self.bus.request(self.keys.sim_info, None, SimInfo, timeout=5.0)
            except RequestError as exc:  # a loaded sim answers late: asked again at the next batch
                self.log.warning("%s; asking again at the next state batch", exc)
                return
            self.timebase = Timebase(info.physics_hz, info.control_hz)
        if batch.tick[-1] <= self.sim_tick:
            if repeated:
                self.lockstep.answer_repeat()  # the sim publishes a tick again while it waits on it
            return
        self.sim_tick, self.sim_stamp_ns = batch.tick[-1], batch.stamp_ns[-1]
        self.contacts = batch.contacts[-1]
        if self.next_tick is None:
            self.next_tick = self.sim_tick  # the first tick we may still decide
        self._report_due()

    def _report_due(self) -> None:
        """What happened at the ticks the sim has reached."""
        while self.reports and self.reports[0][0] <= self.sim_stamp_ns:
            self._report(self.reports.popleft()[1])

    def _follow_new_sim(self, epoch: int) -> None:
        """A (re)started sim: its time begins again at zero and its world is new, so what
        was planned for the old one is dropped."""
        if self.epoch is not None:
            dropped = self.executor.abort()
            if dropped:  # the mission learns it from the status at once, not at its timeout
                self.aborted = f"the simulator restarted (epoch {epoch}, was {self.epoch}): its world and time are new"
            self.log.warning("the simulator restarted: %d goal(s) dropped; following its new time", dropped)
            self.timebase, self.next_tick, self.sim_tick, self.sim_stamp_ns = None, None, -1, -1
            self.odom, self.newest_odom, self.first_odom_ns = StampedHistory(RECENT_ODOM), None, None
            self.reports.clear()
        self.epoch = epoch

    def _on_odometry(self, batch: OdometryBatch) -> None:
        self.odometry_state.keep(batch)
        if not batch.stamp_ns:  # a reset's state alone
            return
        poses = list(zip(batch.x, batch.y, batch.theta, strict=True))
        for stamp, pose in zip(batch.stamp_ns, poses, strict=True):
            self.odom.add(stamp, pose)
        # (a batch's stamps ascend: its first row is its oldest, its last its newest)
        if self.newest_odom is None or batch.stamp_ns[-1] >= self.newest_odom[0]:
            self.newest_odom = (batch.stamp_ns[-1], poses[-1])
        if self.first_odom_ns is None or batch.stamp_ns[0] < self.first_odom_ns:
            self.first_odom_ns = batch.stamp_ns[0]

    def after_event(self) -> None:
        while self.next_tick is not None and self._may_plan() and self._plan():
            pass
        # A plan from the tick the sim is at reports it now: a controller that joins a held
        # sim (restarted while the mission holds time) says it is there without a new tick.
        self._report_due()
        if self.mark_retries:
            self._retry_marks()

    def _may_plan(self) -> bool:
        """Open loop and idle: when the sim has reached our promise. Closed loop: as soon
        as the odometry the next period needs is there (one period before it), so that
        the next period is decided while the sim steps this one; or, without it, once a
        `state` batch says the sim is past it (then `_pose_for` looks for the row)."""
        if self.executor.mode == CLOSED_LOOP and not self.executor.idle:
            tick = self.next_tick - self.control_period
            return tick <= self.sim_tick or self.timebase.tick_stamp_ns(tick) in self.odom.values
        return self.next_tick <= self.sim_tick

    # -- deciding ahead ----------------------------------------------------------------------

    def _plan(self) -> bool:
        """Decide and promise the ticks from `next_tick` on; False if it must wait."""
        start = self.next_tick
        if self.executor.mode == CLOSED_LOOP:
            found, pose = self._pose_for(start)
            if not found:
                return False
            planned = self._step(start, pose)
            ticks = 1 if self.executor.idle else self.control_period
            segments = [planned]
        else:
            segments, ticks = [], 0
            while True:
                rates = self._step(start + ticks, None)
                if not segments or rates[1:] != segments[-1][1:]:
                    segments.append(rates)
                ticks += 1
                if self.executor.idle or ticks >= OPEN_LOOP_LOOKAHEAD_TICKS:
                    break
        self.next_tick = start + ticks
        wake = None
        if self.executor.mode == CLOSED_LOOP and not self.executor.idle:
            wake = self.timebase.tick_stamp_ns(self.next_tick - self.control_period)  # the odometry we need next
        self.lockstep.promise(self.timebase.tick_stamp_ns(self.next_tick),
                              [CommandSegment(start_ns=s, left=left, right=right) for s, left, right in segments],
                              wake_ns=wake)
        return True

    def _step(self, tick: int, pose: tuple[float, float, float] | None) -> tuple[int, float, float]:
        """The executor's rates from `tick` on, its reports queued for when the sim gets there."""
        stamp = self.timebase.tick_stamp_ns(tick)
        left, right, finished = self.executor.step(stamp, pose)
        e = self.executor
        if pose is not None and self.stall is not None and (remaining := e.remaining(pose)) is not None \
                and self.stall.update(stamp, e.current_goal[0], remaining):
            self._abort(stamp)
            left = right = 0.0
        state = (e.queue_length, e.current, e.goals_done, e.goals_total, self.aborted)
        if state != self.last_status_state or stamp - self.last_status_ns >= STATUS_PERIOD_NS:
            self.last_status_state, self.last_status_ns = state, stamp
            self.reports.append((stamp, ControllerStatus(
                stamp_ns=stamp, mode=e.mode, queue_length=e.queue_length, current_action=e.current,
                goals_done=e.goals_done, goals_total=e.goals_total, actions_done=e.actions_done,
                left=left, right=right, instance=self.instance, aborted=self.aborted)))
        self.reports.extend((event.stamp_ns, event) for event in finished)
        return stamp, left, right

    def _abort(self, stamp_ns: int) -> None:
        index, label = self.executor.current_goal
        touching = f"; touching {', '.join(self.contacts)}" if self.contacts else ""
        self.aborted = (f"goal {index}{f' ({label})' if label else ''} made no progress for "
                        f"{self.stall.stalled_s:g} s of sim time (at {stamp_ns * 1e-9:.1f} s){touching}")
        dropped = self.executor.abort()
        self.log.error("%s: %d goal(s) dropped", self.aborted, dropped)

    def _pose_for(self, tick: int) -> tuple[bool, Pose | None]:
        """Closed loop: (found, the odometry pose one control period before `tick`):
        exactly that row, so that a lockstep run is deterministic. Not found while it is
        still on its way; an idle executor needs none."""
        stamp = self.timebase.tick_stamp_ns(tick - self.control_period)
        newest = None if self.newest_odom is None else self.newest_odom[1]
        pose = self.odom.values.get(stamp)
        if pose is None and self.first_odom_ns is not None and stamp < self.first_odom_ns:
            pose = self.odom.at_or_before(stamp) or newest  # that row will not come: we joined later
        # A row missing among rows we have (a restarted odometry publishing live rows before
        # it has caught up) is waited for, or fetched by `_recover`: never replaced by another.
        if pose is None and self.executor.idle:
            return True, newest
        if pose is None:
            pose = self._recover(stamp)
            if pose is None:
                return False, None
        if self.holding:
            self.log.info("the odometry of sim time %.3f s is there: going on", stamp * 1e-9)
        self.waiting_since, self.next_recovery, self.holding = None, 0.0, False
        return True, pose

    def _recover(self, stamp: int) -> Pose | None:
        """A missing odometry row: after a while ask the odometry's history for it (a batch
        published as a link came up can miss us) and hold the world still until it comes,
        as a lost controller's mission does: a closed loop never acts on a pose it does not
        have, nor on another tick's."""
        now = time.monotonic()
        self.waiting_since = self.waiting_since or now
        if now - self.waiting_since < ODOM_RECOVER_AFTER_S or now < self.next_recovery:
            return None
        self.next_recovery = now + ODOM_HOLD_EVERY_S
        # Exactly that row, from the odometry's history: its latest pose may be of a later
        # tick (the odometry can be ahead of our plan), and a plan on it would make the run
        # depend on how late the row was (a loaded machine: not bit-identical).
        pose = self._odometry_pose(stamp)
        if pose is not None:
            return pose
        waiting_for = f"the odometry of sim time {stamp * 1e-9:.3f} s"
        if not self.holding:
            self.holding = True
            self.log.warning("no odometry for sim time %.3f s: holding the world until it comes (is the odometry "
                             "running?)", stamp * 1e-9)
            e = self.executor
            self.status_pub.put(ControllerStatus(
                stamp_ns=max(self.sim_stamp_ns, 0), mode=e.mode, queue_length=e.queue_length,
                current_action=e.current, goals_done=e.goals_done, goals_total=e.goals_total,
                actions_done=e.actions_done, left=0.0, right=0.0, instance=self.instance, aborted=self.aborted,
                waiting_for=waiting_for))
        self.lockstep.hold()
        return None

    def _odometry_pose(self, stamp: int) -> Pose | None:
        """The pose of the odometry's row of `stamp` from `odom/history`, None if it has none (yet)."""
        try:
            batches = fetch_history(self.bus, self.keys.odom_history, OdometryBatch, stamp - 1, stamp + 1, timeout=1.0)
        except RequestError:
            return None
        for batch in batches:
            if stamp in batch.stamp_ns:
                i = batch.stamp_ns.index(stamp)
                return batch.x[i], batch.y[i], batch.theta[i]
        return None

    # -- reporting when the sim gets there ---------------------------------------------------

    def _report(self, event: object) -> None:
        if isinstance(event, ControllerStatus):
            self.status_pub.put(event)
            return
        self.log.info("%s done (goal %d%s) at %.3f s", event.kind, event.goal_index,
                      f", {event.label}" if event.label else "", event.stamp_ns * 1e-9)
        if event.kind == "FORWARD" and self.mark:
            self._send_mark(MarkRequest(stamp_ns=event.stamp_ns, label=event.label), time.monotonic())

    def _send_mark(self, request: MarkRequest, first_attempt: float) -> None:
        self.bus.request_async(self.keys.markers_mark, request, Marker, self.inbox, (request, first_attempt),
                               timeout=MARK_REPLY_TIMEOUT_S)

    def _on_mark_answer(self, answer: Answer) -> None:
        request, first_attempt = answer.tag
        if answer.error is None:
            return
        if time.monotonic() - first_attempt > MARK_GIVE_UP_S:
            self.log.error("marker %r at %.3f s lost: %s", request.label, request.stamp_ns * 1e-9, answer.error)
            return
        self.log.warning("marker %r at %.3f s not recorded yet (%s): trying again", request.label,
                         request.stamp_ns * 1e-9, answer.error)
        self.mark_retries.append((time.monotonic() + MARK_RETRY_S, request, first_attempt))

    def _retry_marks(self) -> None:
        now = time.monotonic()
        due = [(request, first) for at, request, first in self.mark_retries if at <= now]
        self.mark_retries = [entry for entry in self.mark_retries if entry[0] > now]
        for request, first_attempt in due:
            self._send_mark(request, first_attempt)

    def _on_goals(self, request: GoalsRequest) -> GoalsReply:
        if not request.goals:  # a question, not an order: what the controller has
            return GoalsReply(accepted=0, queue_length=self.executor.queue_length,
                              goals_total=self.executor.goals_total, instance=self.instance)
        if len(request.goals) > MAX_GOALS_PER_REQUEST:
            raise BadRequest(f"{len(request.goals)} goals in one request; at most {MAX_GOALS_PER_REQUEST}")
        try:
            for index, goal in enumerate(request.goals):
                validate_goal(goal, index)
        except GoalError as exc:
            raise BadRequest(f"{exc}; no goal was queued") from exc
        self.executor.add_goals(request.goals, not_before_ns=request.start_stamp_ns)
        self.aborted = ""
        self.log.info("queued %d goal(s); %d in total", len(request.goals), self.executor.goals_total)
        return GoalsReply(accepted=len(request.goals), queue_length=self.executor.queue_length,
                          goals_total=self.executor.goals_total, instance=self.instance)
