"""`wheelmesh sim`: the PyBullet simulator as a Zenoh service. It owns time.

Every control period (whole physics steps) it publishes `clock`, `joint_states` and
`ground_truth` stamped with sim time, then waits according to its pacing, applies the
latest `cmd/wheels` and steps the physics. Pacing:
- real time times a factor (`--realtime-factor 1`, `5`, ...; 0 = as fast as possible);
- lockstep (`--lockstep`): the next tick starts only when every live participant has
  acknowledged the current one (see shared/lockstep.py); a real-time factor then caps
  the pace (`--lockstep --realtime-factor 0` runs as fast as the slowest participant).
All PyBullet calls and all query answers happen on this one thread.
"""

from __future__ import annotations

import argparse
import logging
import math
import queue
import time
from collections.abc import Callable

from services.sim.physics import Physics
from services.sim.world import BOXES, COURSE_CORNERS, TrueRobot
from shared.bus import BadRequest, QueryEvent
from shared.kinematics import wrap_angle
from shared.messages import (
    Clock,
    GroundTruth,
    JointStates,
    NominalRobot,
    ResetReply,
    ResetRequest,
    SimInfo,
    TickAck,
    WheelCommand,
)
from shared.params import NOMINAL_RADIUS, NOMINAL_SEPARATION
from shared.service import ConfigError, ServiceContext, add_service_arguments

log = logging.getLogger("wheelmesh.sim")
REPEAT_TICK_AFTER_S = 1.0  # wall s a lockstep tick waits before it is published again


class LockstepStalled(RuntimeError):
    """A participant stopped answering ticks."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    sim = parser.add_argument_group("simulation")
    sim.add_argument("--gui", action="store_true", help="open PyBullet's window (default: headless DIRECT)")
    sim.add_argument("--physics-hz", type=float, default=240.0, help="physics step rate, Hz of sim time")
    sim.add_argument("--control-hz", type=float, default=60.0,
                     help="publish/command rate, Hz of sim time; must divide --physics-hz")
    sim.add_argument("--realtime-factor", type=float, default=1.0,
                     help="sim seconds per wall second, an upper bound in lockstep; 0 = as fast as possible")
    sim.add_argument("--lockstep", action="store_true",
                     help="advance only when every lockstep participant has answered the tick")
    sim.add_argument("--lockstep-timeout", type=float, default=10.0,
                     help="wall seconds to wait for a participant before failing")
    sim.add_argument("--command-timeout", type=float, default=0.5,
                     help="stop the wheels after this many sim seconds without a command; 0 disables")
    truth = parser.add_argument_group("the robot's true geometry (never read by the estimators)")
    truth.add_argument("--true-radius-left", type=float, default=NOMINAL_RADIUS, help="m")
    truth.add_argument("--true-radius-right", type=float, default=NOMINAL_RADIUS, help="m")
    truth.add_argument("--true-separation", type=float, default=NOMINAL_SEPARATION, help="m")
    truth.add_argument("--wheel-torque-limit", type=float, default=TrueRobot.wheel_torque_limit, help="N m")


def run(args: argparse.Namespace) -> int:
    steps = args.physics_hz / args.control_hz if args.control_hz > 0 else 0
    if args.physics_hz <= 0 or args.control_hz <= 0 or abs(steps - round(steps)) > 1e-9:
        raise ConfigError(
            f"--control-hz {args.control_hz:g} must be positive and divide --physics-hz {args.physics_hz:g}"
        )
    if args.realtime_factor < 0:
        raise ConfigError("--realtime-factor must be >= 0 (0 = as fast as possible)")
    if args.command_timeout < 0 or args.lockstep_timeout <= 0:
        raise ConfigError("--command-timeout must be >= 0 and --lockstep-timeout > 0")
    robot = TrueRobot(
        radius_left=args.true_radius_left,
        radius_right=args.true_radius_right,
        separation=args.true_separation,
        wheel_torque_limit=args.wheel_torque_limit,
    )
    try:
        robot.validate()
    except ValueError as exc:
        raise ConfigError(f"true robot: {exc}") from exc
    with ServiceContext(args, "sim", hub=True) as ctx:
        simulator = Simulator(ctx, lambda: Physics(robot, physics_hz=args.physics_hz, gui=args.gui), args,
                              steps_per_tick=round(steps))
        try:
            simulator.run()
        except LockstepStalled as exc:
            log.error("%s", exc)
            return 1
        finally:
            simulator.physics.close()
    return 0


class Simulator:
    def __init__(self, ctx: ServiceContext, new_physics: Callable[[], Physics], args: argparse.Namespace, *,
                 steps_per_tick: int):
        self.ctx = ctx
        self.new_physics = new_physics
        self.physics = new_physics()
        self.steps_per_tick = steps_per_tick
        self.physics_hz = args.physics_hz
        self.control_hz = args.control_hz
        self.realtime_factor = args.realtime_factor
        self.lockstep = args.lockstep
        self.lockstep_timeout = args.lockstep_timeout
        self.command_timeout_ns = int(args.command_timeout * 1e9)
        self.joint_names = list(self.physics.robot.joints)

        self.tick = 0
        self.steps = 0
        self.command = WheelCommand(left=0.0, right=0.0)
        self.command_received_ns: int | None = None
        self.acked: dict[str, int] = {}  # live participant -> last acknowledged stamp
        self.awaited_command_ns = -1  # a participant said it commanded this tick
        self.command_stamp_ns = -1  # the newest stamp a received command carried

        bus, keys = ctx.bus, ctx.keys
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.clock_pub = bus.publisher(keys.clock)
        self.joint_pub = bus.publisher(keys.joint_states)
        self.truth_pub = bus.publisher(keys.ground_truth)
        bus.subscribe_to(keys.cmd_wheels, WheelCommand, self.inbox)
        bus.subscribe_to(keys.lockstep_acks, TickAck, self.inbox)
        bus.serve(keys.sim_info, None, self._info, self.inbox)
        bus.serve(keys.sim_reset, ResetRequest, self._reset, self.inbox)
        ctx.serve_stats(self.inbox)
        bus.watch_tokens(keys.lockstep_participants, self._on_participant)

    # -- time --------------------------------------------------------------------------

    @property
    def stamp_ns(self) -> int:
        # From the integer step count, so sim time never accumulates rounding error.
        return self.steps * 1_000_000_000 // round(self.physics_hz)

    def run(self) -> None:
        log.info(
            "running: %g Hz physics, %g Hz control, %s", self.physics_hz, self.control_hz, self._pacing_name()
        )
        wall_start = time.monotonic()
        self._publish_state()
        while not self.ctx.stop.is_set():
            if self.lockstep:
                self._wait_for_participants()
            if self.realtime_factor > 0:  # in lockstep: an upper bound on the pace
                due = wall_start + self.stamp_ns * 1e-9 / self.realtime_factor
                self._handle_until(due)
            elif not self.lockstep:
                self._handle_pending()
            if self.ctx.stop.is_set():
                break
            self._apply_command()
            self.physics.step(self.steps_per_tick)
            self.steps += self.steps_per_tick
            self.tick += 1
            self._publish_state()
        log.info("stopped at tick %d, sim time %.3f s", self.tick, self.stamp_ns * 1e-9)

    def _pacing_name(self) -> str:
        pace = f"real time x{self.realtime_factor:g}" if self.realtime_factor > 0 else "as fast as possible"
        return f"lockstep, at most {pace}" if self.lockstep and self.realtime_factor > 0 else (
            "lockstep" if self.lockstep else pace)

    def _handle_until(self, due: float) -> None:
        while True:
            remaining = due - time.monotonic()
            if remaining <= 0:
                self._handle_pending()
                return
            try:
                self._handle(self.inbox.get(timeout=remaining))
            except queue.Empty:
                return

    def _handle_pending(self) -> None:
        while True:
            try:
                self._handle(self.inbox.get_nowait())
            except queue.Empty:
                return

    def _wait_for_participants(self) -> None:
        self._handle_pending()
        stamp = self.stamp_ns
        deadline = time.monotonic() + self.lockstep_timeout
        repeat_at = time.monotonic() + REPEAT_TICK_AFTER_S
        announced_empty = False
        while not self.ctx.stop.is_set():
            if not self.acked:
                # Nobody to wait for: hold time still until a participant joins.
                if not announced_empty:
                    log.info("lockstep: waiting for participants at tick %d", self.tick)
                    announced_empty = True
                deadline = time.monotonic() + self.lockstep_timeout
            else:
                late = [name for name, acked in self.acked.items() if acked < stamp]
                command_due = self.awaited_command_ns >= stamp and self.command_stamp_ns < stamp
                if not late and not command_due:
                    return
                if not late:
                    late = ["(the wheel command announced for this tick)"]
                if time.monotonic() > repeat_at:
                    # A state published in the moment a link came up can be missed;
                    # receivers treat a repeated stamp as no motion.
                    log.info("lockstep: repeating tick %d for %s", self.tick, ", ".join(sorted(late)))
                    self._publish_state()
                    repeat_at = time.monotonic() + REPEAT_TICK_AFTER_S
                if time.monotonic() > deadline:
                    raise LockstepStalled(
                        f"lockstep: participant(s) {', '.join(sorted(late))} did not answer tick "
                        f"{self.tick} (sim time {stamp * 1e-9:.3f} s) within {self.lockstep_timeout:g} s"
                    )
            try:
                self._handle(self.inbox.get(timeout=0.05))
            except queue.Empty:
                pass

    # -- inputs ------------------------------------------------------------------------

    def _handle(self, event: object) -> None:
        if isinstance(event, WheelCommand):
            # A late command for an older tick must not win; unstamped (0) ones always do.
            if event.stamp_ns >= self.command_stamp_ns or event.stamp_ns == 0:
                self.command = event
                self.command_stamp_ns = max(self.command_stamp_ns, event.stamp_ns)
                self.command_received_ns = self.stamp_ns
        elif isinstance(event, TickAck):
            if event.participant in self.acked:
                self.acked[event.participant] = max(self.acked[event.participant], event.stamp_ns)
                if event.commanded:
                    self.awaited_command_ns = max(self.awaited_command_ns, event.stamp_ns)
        elif isinstance(event, QueryEvent):
            event.answer()
        elif isinstance(event, tuple) and event[0] == "participant":
            _, name, joined = event
            if joined and name not in self.acked:
                log.info("lockstep participant joined: %s", name)
                self.acked[name] = -1
                # It may have missed the current tick: publish it again (receivers
                # treat a repeated stamp as no motion).
                self._publish_state()
            elif not joined and name in self.acked:
                log.info("lockstep participant left: %s", name)
                del self.acked[name]

    def _on_participant(self, token_key: str, alive: bool) -> None:
        self.inbox.put(("participant", token_key.rsplit("/", 1)[-1], alive))

    def _apply_command(self) -> None:
        command = self.command
        if self.command_timeout_ns and (
            self.command_received_ns is None or self.stamp_ns - self.command_received_ns > self.command_timeout_ns
        ):
            if command.left != 0.0 or command.right != 0.0:
                log.warning("no wheel command for %.2f s of sim time: stopping the wheels",
                            self.command_timeout_ns * 1e-9)
                self.command = command = WheelCommand(left=0.0, right=0.0)
        self.physics.set_wheel_rates(command.left, command.right)

    # -- outputs -----------------------------------------------------------------------

    def _publish_state(self) -> None:
        stamp = self.stamp_ns
        positions, velocities = self.physics.wheel_states()
        x, y, theta, v, omega = self.physics.pose()
        self.joint_pub.put(JointStates(stamp_ns=stamp, name=self.joint_names, position=positions, velocity=velocities))
        self.truth_pub.put(GroundTruth(stamp_ns=stamp, x=x, y=y, theta=wrap_angle(theta), v=v, omega=omega))
        # Receivers match these by stamp: Zenoh does not keep order across keys.
        self.clock_pub.put(Clock(stamp_ns=stamp, tick=self.tick))

    # -- queries -----------------------------------------------------------------------

    def _info(self, _request: None) -> SimInfo:
        return SimInfo(
            robot=self.ctx.keys.robot,
            physics_hz=self.physics_hz,
            control_hz=self.control_hz,
            pacing=self._pacing_name(),
            realtime_factor=self.realtime_factor,
            command_timeout_s=self.command_timeout_ns * 1e-9,
            nominal=NominalRobot(radius=NOMINAL_RADIUS, separation=NOMINAL_SEPARATION),
            boxes=BOXES,
            course=COURSE_CORNERS,
            joints=self.joint_names,
        )

    def _reset(self, request: ResetRequest) -> ResetReply:
        if not all(math.isfinite(value) for value in (request.x, request.y, request.theta)):
            raise BadRequest(f"reset pose must be finite, got ({request.x}, {request.y}, {request.theta})")
        if request.fresh_physics:
            # A new PyBullet world: no solver warm start or contact cache carries over,
            # so what follows is the same whatever ran before (deterministic missions).
            # Its encoders restart at zero, bit for bit: reset the odometry with it.
            self.physics.close()
            self.physics = self.new_physics()
        self.physics.place(request.x, request.y, request.theta)
        self.command = WheelCommand(left=0.0, right=0.0)
        log.info("robot placed at (%.3f, %.3f, %.3f)", request.x, request.y, request.theta)
        x, y, theta, _v, _omega = self.physics.pose()
        return ResetReply(stamp_ns=self.stamp_ns, x=x, y=y, theta=theta)
