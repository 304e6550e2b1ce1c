"""`wheelmesh controller`: goals in; wheel commands every tick out.

On every sim tick (the `clock`) it asks the GoalExecutor (shared/core/goal_executor.py)
for the wheel rates of the coming control period, publishes them on `cmd/wheels` stamped
with the tick, publishes `controller/status` (on change, else twice a sim second), and
acknowledges the tick for lockstep. Time is sim time from the clock, never the wall
clock. In closed loop it acts on the odometry of the previous tick (one control period
of latency). After each FORWARD it calls `markers/mark`, as the seed's controller called
`/mark_position`. Goals arrive on the queryable `controller/goals`.
"""

from __future__ import annotations

import argparse
import threading
import time

from shared.contract.keys import Keys
from shared.contract.messages import (
    Clock,
    ControllerStatus,
    GoalsReply,
    GoalsRequest,
    Marker,
    MarkRequest,
    Odometry,
    WheelCommand,
)
from shared.contract.params import ParamsError, load_params
from shared.core.goal_executor import CLOSED_LOOP, MODES, OPEN_LOOP, Finished, GoalExecutor
from shared.core.inverse_kinematics import DRIVE_WHEEL_SPEED, ROTATE_WHEEL_SPEED, GoalError, validate_goal
from shared.mesh.bus import BadRequest, Bus, RequestError
from shared.mesh.lockstep import LockstepParticipant, latest_odometry
from shared.mesh.service import ConfigError, Node, ServiceContext, add_service_arguments

MAX_GOALS_PER_REQUEST = 10_000
ODOM_RECOVER_AFTER_S = 0.5  # wall s: then ask odometry for its latest pose
ODOM_GIVE_UP_AFTER_S = 10.0  # wall s: then act on the latest pose we have
RECENT_ODOM = 8  # odometry messages kept by stamp
STATUS_PERIOD_NS = 500_000_000  # sim time between status messages when nothing changes


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser, zenoh_mode_flag=False)  # --mode is ours; Zenoh's is --zenoh-mode
    parser.add_argument("--mode", dest="control_mode", choices=MODES, default=OPEN_LOOP,
                        help="open-loop: the seed's timed actions; closed-loop: steer on odometry")
    parser.add_argument("--params", metavar="FILE.toml|PRESET", default=None,
                        help="believed geometry and gains k_f, k_r: a calibration file, 'nominal' or 'seed'")
    parser.add_argument("--drive-wheel-speed", type=float, default=DRIVE_WHEEL_SPEED, help="rad/s")
    parser.add_argument("--rotate-wheel-speed", type=float, default=ROTATE_WHEEL_SPEED, help="rad/s")
    parser.add_argument("--no-markers", action="store_true", help="do not call markers/mark after each FORWARD")


def run(args: argparse.Namespace) -> int:
    try:
        params = load_params(args.params)
    except ParamsError as exc:
        raise ConfigError(str(exc)) from exc
    for flag in ("drive_wheel_speed", "rotate_wheel_speed"):
        if not 0 < getattr(args, flag) <= 50:
            raise ConfigError(f"--{flag.replace('_', '-')} must be in (0, 50] rad/s")
    executor = GoalExecutor(params.geometry, k_f=params.k_f, k_r=params.k_r, mode=args.control_mode,
                            drive_wheel_speed=args.drive_wheel_speed, rotate_wheel_speed=args.rotate_wheel_speed)
    with ServiceContext(args, "controller") as ctx:
        ControllerService(ctx.bus, ctx.keys, ctx.stop, executor, mark=not args.no_markers).run()
    return 0


class ControllerService(Node):
    def __init__(self, bus: Bus, keys: Keys, stop: threading.Event, executor: GoalExecutor, *, mark: bool = True):
        super().__init__("controller", bus, keys, stop)
        self.executor = executor
        self.mark = mark
        self.last_tick = -1
        self.pending_tick: Clock | None = None
        self.last_status_state: tuple | None = None
        self.last_status_ns = 0
        self.odom: Odometry | None = None  # the newest
        self.recent_odom: dict[int, Odometry] = {}  # by stamp, the last few ticks
        self.previous_stamp: int | None = None
        self.status_pub = bus.publisher(keys.controller_status)
        self.subscribe(keys.clock, Clock, self._on_clock)
        self.subscribe(keys.odom, Odometry, self._on_odometry)
        self.serve(keys.controller_goals, GoalsRequest, self._on_goals)
        self.serve_stats()
        self.lockstep = LockstepParticipant(bus, keys, "controller", commands=True)
        self.log.info("mode %s, k_f %.5f, k_r %.5f", executor.mode, executor.k_f, executor.k_r)

    def after_event(self) -> None:
        if self.pending_tick is not None:
            clock, self.pending_tick = self.pending_tick, None
            self._on_tick(clock)

    def _on_clock(self, clock: Clock) -> None:
        # A repeat is for a late joiner, not for us. Outside lockstep, if we fall behind,
        # only the newest tick is worth a command.
        if clock.tick > self.last_tick:
            self.last_tick = clock.tick
            self.pending_tick = clock
        else:
            self.lockstep.answer_repeat(clock.stamp_ns)

    def _on_odometry(self, odom: Odometry) -> None:
        self.recent_odom[odom.stamp_ns] = odom
        if len(self.recent_odom) > RECENT_ODOM:
            del self.recent_odom[min(self.recent_odom)]
        if self.odom is None or odom.stamp_ns >= self.odom.stamp_ns:
            self.odom = odom

    def _on_tick(self, clock: Clock) -> None:
        pose = None
        if self.executor.mode == CLOSED_LOOP:
            # The odometry of the previous tick: one control period of latency, as on a
            # real robot, and odometry and controller work on a tick side by side.
            odom = self.odom if self.previous_stamp is None else self._odometry_at(self.previous_stamp)
            pose = None if odom is None else (odom.x, odom.y, odom.theta)
        self.previous_stamp = clock.stamp_ns
        if pose is None and self.executor.mode == CLOSED_LOOP and not self.executor.idle:
            left, right, finished = 0.0, 0.0, []  # no odometry yet: hold still
        else:
            left, right, finished = self.executor.step(clock.stamp_ns, pose)
        self.lockstep.command(WheelCommand(left=left, right=right, stamp_ns=clock.stamp_ns))
        self._publish_status(clock.stamp_ns, left, right)
        for event in finished:
            self._on_finished(event)
        self.lockstep.ack(clock.stamp_ns, commanded=True)

    def _publish_status(self, stamp_ns: int, left: float, right: float) -> None:
        """On every change of state, and every STATUS_PERIOD_NS of sim time in between
        (the wheel commands themselves are on `cmd/wheels` every tick)."""
        e = self.executor
        state = (e.queue_length, e.current, e.goals_done, e.goals_total)
        if state == self.last_status_state and stamp_ns - self.last_status_ns < STATUS_PERIOD_NS:
            return
        self.last_status_state, self.last_status_ns = state, stamp_ns
        self.status_pub.put(ControllerStatus(
            stamp_ns=stamp_ns, mode=e.mode, queue_length=e.queue_length, current_action=e.current,
            goals_done=e.goals_done, goals_total=e.goals_total, actions_done=e.actions_done,
            left=left, right=right,
        ))

    def _odometry_at(self, stamp_ns: int) -> Odometry | None:
        """The odometry of the tick at `stamp_ns`, waiting for it (it comes from another
        process); exactly that one, so that a lockstep run is deterministic."""
        start = time.monotonic()
        recovered = False
        while stamp_ns not in self.recent_odom:
            if self.odom is not None and self.odom.stamp_ns > stamp_ns:
                return self.odom  # that tick's odometry will not come (it joined later)
            waited = time.monotonic() - start
            if waited > ODOM_GIVE_UP_AFTER_S or self.stop.is_set():
                self.log.warning("no odometry for sim time %.3f s: acting on the latest", stamp_ns * 1e-9)
                return self.odom
            if waited > ODOM_RECOVER_AFTER_S and not recovered:
                recovered = True
                odom = latest_odometry(self.bus, self.keys)
                if odom is not None:
                    self._on_odometry(odom)
                continue
            self.handle_next(0.05)
        return self.recent_odom[stamp_ns]

    def _on_finished(self, event: Finished) -> None:
        self.log.info("%s done (goal %d%s) at %.3f s", event.kind, event.goal_index,
                      f", {event.label}" if event.label else "", event.stamp_ns * 1e-9)
        if event.kind == "FORWARD" and self.mark:
            try:
                self.bus.request(self.keys.markers_mark, MarkRequest(stamp_ns=event.stamp_ns, label=event.label),
                                 Marker, timeout=3.0)
            except RequestError as exc:
                self.log.warning("could not record a marker: %s", exc)

    def _on_goals(self, request: GoalsRequest) -> GoalsReply:
        if not request.goals:
            raise BadRequest("no goals given")
        if len(request.goals) > MAX_GOALS_PER_REQUEST:
            raise BadRequest(f"{len(request.goals)} goals in one request; at most {MAX_GOALS_PER_REQUEST}")
        try:
            for index, goal in enumerate(request.goals):
                validate_goal(goal, index)
        except GoalError as exc:
            raise BadRequest(f"{exc}; no goal was queued") from exc
        self.executor.add_goals(request.goals, not_before_ns=request.start_stamp_ns)
        self.log.info("queued %d goal(s); %d in total", len(request.goals), self.executor.goals_total)
        return GoalsReply(accepted=len(request.goals), queue_length=self.executor.queue_length,
                          goals_total=self.executor.goals_total)
