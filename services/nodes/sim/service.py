"""`wheelmesh sim`: the PyBullet simulator as a Zenoh service. It owns time.

Every control period (whole physics steps) it records the state (wheel encoders, the
true pose, what touches the robot, the command applied) as one row, and publishes the
rows as a `state` batch every `--batch` ticks and always before it waits for anything,
with the newest row also on the per-tick keys `clock`, `joint_states` and
`ground_truth`. Before each step it applies the wheel rates the commanding participant
scheduled for that stamp, else the latest `cmd/wheels`. Pacing:
- real time times a factor (`--realtime-factor 1`, `5`, ...; 0 = as fast as possible);
- lockstep (`--lockstep`): the sim steps every tick stamped below the smallest live
  promise (`@lockstep/horizon/<name>`, shared/core/barrier.py) and waits only there; a
  real-time factor then caps the pace (`--lockstep --realtime-factor 0` runs as fast as
  the participants' promises allow).
How imperfect the robot is (`--realism ideal|lab|rough|FILE.toml`, services/nodes/sim/
realism.py): encoder counts, non-systematic slip in what the encoders report, motor rate
noise; seeded, restarted with every fresh physics world. The truth stays exact.
All PyBullet calls and all query answers happen on this one thread.
"""

from __future__ import annotations

import argparse
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import msgspec

from services.nodes.sim.physics import Physics
from services.nodes.sim.realism import Imperfections
from services.nodes.sim.robot import TrueRobot
from shared.contract.course import COURSE_CORNERS, DEFAULT_WORLD, WORLDS
from shared.contract.keys import Keys
from shared.contract.messages import (
    Clock,
    GroundTruth,
    HistoryRequest,
    Horizon,
    JointStates,
    NominalRobot,
    ResetReply,
    ResetRequest,
    SimInfo,
    StateBatch,
    WheelCommand,
    reset_pose_problem,
)
from shared.contract.params import NOMINAL_RADIUS, NOMINAL_SEPARATION
from shared.contract.realism import PRESETS, Realism, load_realism
from shared.core.barrier import CommandSchedule, LockstepBarrier
from shared.core.kinematics import wrap_angle
from shared.core.limits import WheelLimits
from shared.core.timebase import Timebase
from shared.mesh.batch_history import BatchHistory
from shared.mesh.bus import BadRequest, Bus
from shared.mesh.service import ConfigError, Node, ServiceContext, add_service_arguments

COMMAND_STAMP_WINDOW_NS = 10_000_000_000  # a cmd/wheels stamp must be within 10 s of sim time
REPEAT_TICK_AFTER_S = 1.0  # wall s a lockstep tick waits before it is published again
DEFAULT_BATCH_TICKS = 30  # see the README's Performance section for the measurement


class LockstepStalled(RuntimeError):
    """A participant stopped answering ticks."""


@dataclass(frozen=True)
class Pacing:
    physics_hz: float = 240.0
    control_hz: float = 60.0
    realtime_factor: float = 1.0  # 0 = as fast as possible; an upper bound in lockstep
    lockstep: bool = False
    lockstep_timeout_s: float = 10.0  # wall s
    command_timeout_s: float = 0.5  # sim s; 0 disables
    batch_ticks: int = DEFAULT_BATCH_TICKS  # rows per `state` batch, at most

    @property
    def timebase(self) -> Timebase:
        return Timebase(self.physics_hz, self.control_hz)

    def validate(self) -> None:
        steps = self.physics_hz / self.control_hz if self.control_hz > 0 else 0
        if self.physics_hz <= 0 or self.control_hz <= 0 or abs(steps - round(steps)) > 1e-9:
            raise ConfigError(
                f"--control-hz {self.control_hz:g} must be positive and divide --physics-hz {self.physics_hz:g}")
        if self.realtime_factor < 0:
            raise ConfigError("--realtime-factor must be >= 0 (0 = as fast as possible)")
        if self.command_timeout_s < 0 or self.lockstep_timeout_s <= 0:
            raise ConfigError("--command-timeout must be >= 0 and --lockstep-timeout > 0")
        if not 1 <= self.batch_ticks <= 10_000:
            raise ConfigError("--batch must be between 1 and 10000 ticks")

    def describe(self) -> str:
        pace = f"real time x{self.realtime_factor:g}" if self.realtime_factor > 0 else "as fast as possible"
        if self.lockstep:
            return f"lockstep, at most {pace}" if self.realtime_factor > 0 else "lockstep"
        return pace


class _Rows:
    """The rows of the next StateBatch, column by column."""

    def __init__(self) -> None:
        self.columns: dict[str, list] = {name: [] for name in StateBatch.__struct_fields__
                                         if name not in ("joints", "epoch")}

    def __len__(self) -> int:
        return len(self.columns["stamp_ns"])

    def add(self, stamp_ns: int, tick: int, positions: list[float], velocities: list[float],
            pose: tuple[float, float, float, float, float], applied: tuple[float, float], contacts: list[str]) -> None:
        c = self.columns
        c["stamp_ns"].append(stamp_ns)
        c["tick"].append(tick)
        c["left_position"].append(positions[0])
        c["right_position"].append(positions[1])
        c["left_velocity"].append(velocities[0])
        c["right_velocity"].append(velocities[1])
        for name, value in zip(("x", "y", "theta", "v", "omega"), pose, strict=True):
            c[name].append(value)
        c["command_left"].append(applied[0])
        c["command_right"].append(applied[1])
        c["contacts"].append(contacts)

    def batch(self, joints: list[str], epoch: int) -> StateBatch:
        return StateBatch(joints=joints, epoch=epoch, **{name: list(values) for name, values in self.columns.items()})

    def clear(self) -> None:
        for values in self.columns.values():
            values.clear()


class SecondSimulator(RuntimeError):
    """Another simulator serves the same robot name."""


@dataclass(frozen=True)
class OtherSim:
    """Another simulator's token appeared for our robot (its epoch)."""

    epoch: int


@dataclass(frozen=True)
class ParticipantChange:
    """A lockstep participant's liveliness token appeared or vanished."""

    name: str
    alive: bool


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    defaults = Pacing()
    sim = parser.add_argument_group("simulation")
    sim.add_argument("--gui", action="store_true", help="open PyBullet's window (default: headless DIRECT)")
    sim.add_argument("--world", choices=sorted(WORLDS), default=DEFAULT_WORLD,
                     help="boxes: the seed's course around three boxes; open: an empty floor (calibration)")
    sim.add_argument("--physics-hz", type=float, default=defaults.physics_hz, help="physics step rate, Hz of sim time")
    sim.add_argument("--control-hz", type=float, default=defaults.control_hz,
                     help="publish/command rate, Hz of sim time; must divide --physics-hz")
    sim.add_argument("--realtime-factor", type=float, default=defaults.realtime_factor,
                     help="sim seconds per wall second, an upper bound in lockstep; 0 = as fast as possible")
    sim.add_argument("--lockstep", action="store_true",
                     help="advance only when every lockstep participant has answered the tick")
    sim.add_argument("--lockstep-timeout", type=float, default=defaults.lockstep_timeout_s,
                     help="wall seconds to wait for a participant before failing")
    sim.add_argument("--command-timeout", type=float, default=defaults.command_timeout_s,
                     help="stop the wheels after this many sim seconds without a command; 0 disables")
    sim.add_argument("--batch", type=int, default=defaults.batch_ticks,
                     help="ticks per `state` batch, at most (a batch also goes out whenever the sim waits)")
    sim.add_argument("--max-wheel-rate", type=float, default=WheelLimits.max_rate,
                     help="rad/s: every command is clamped to it (nan: no limit)")
    sim.add_argument("--max-wheel-acceleration", type=float, default=WheelLimits.max_acceleration,
                     help="rad/s^2 (default nan: no limit)")
    noise = parser.add_argument_group("how imperfect the robot is (seeded; the truth stays exact)")
    noise.add_argument("--realism", default="ideal", metavar="PRESET|FILE.toml",
                       help=f"a preset ({', '.join(PRESETS)}; default ideal) or a TOML file of the fields below")
    noise.add_argument("--encoder-counts", type=int, default=None, help="per wheel revolution (0: exact)")
    noise.add_argument("--slip", type=float, default=None,
                       help="m^2 per m: variance of a wheel's measured travel per metre rolled")
    noise.add_argument("--motor-noise", type=float, default=None, help="relative std of a motor's rate, per tick")
    noise.add_argument("--noise-seed", type=int, default=None, help="seed of the random streams")
    truth = parser.add_argument_group("the robot's true geometry (never read by the estimators)")
    truth.add_argument("--true-radius-left", type=float, default=NOMINAL_RADIUS, help="m")
    truth.add_argument("--true-radius-right", type=float, default=NOMINAL_RADIUS, help="m")
    truth.add_argument("--true-separation", type=float, default=NOMINAL_SEPARATION, help="m")
    truth.add_argument("--wheel-torque-limit", type=float, default=TrueRobot.wheel_torque_limit, help="N m")


def run(args: argparse.Namespace) -> int:
    pacing = Pacing(physics_hz=args.physics_hz, control_hz=args.control_hz, realtime_factor=args.realtime_factor,
                    lockstep=args.lockstep, lockstep_timeout_s=args.lockstep_timeout,
                    command_timeout_s=args.command_timeout, batch_ticks=args.batch)
    pacing.validate()
    robot = TrueRobot(radius_left=args.true_radius_left, radius_right=args.true_radius_right,
                      separation=args.true_separation, wheel_torque_limit=args.wheel_torque_limit)
    try:
        robot.validate()
    except ValueError as exc:
        raise ConfigError(f"true robot: {exc}") from exc
    limits = WheelLimits(args.max_wheel_rate, args.max_wheel_acceleration)
    try:
        limits.validate()
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    realism = realism_from_args(args)
    with ServiceContext(args, "sim", hub=True) as ctx:
        running = ctx.bus.tokens(ctx.keys.sims)
        if running:
            raise ConfigError(f"another simulator already serves robot {args.robot!r} ({running[0]}); "
                              "give this one another --robot")
        simulator = Simulator(ctx.bus, ctx.keys, ctx.stop, pacing,
                              lambda: Physics(robot, physics_hz=pacing.physics_hz, gui=args.gui, world=args.world),
                              world=args.world, limits=limits, realism=realism)
        try:
            simulator.run()
        except (LockstepStalled, SecondSimulator) as exc:
            simulator.log.error("%s", exc)
            return 1
        finally:
            simulator.physics.close()
    return 0


def realism_from_args(args: argparse.Namespace) -> Realism:
    """The preset or file of `--realism`, with the fields its own flags give."""
    try:
        realism = load_realism(args.realism)
        changes = {field: value for field, value in (
            ("encoder_counts", args.encoder_counts), ("slip", args.slip), ("motor_noise", args.motor_noise),
            ("seed", args.noise_seed)) if value is not None}
        realism = msgspec.structs.replace(realism, **changes)
        realism.validate()
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    return realism


class Simulator(Node):
    def __init__(self, bus: Bus, keys: Keys, stop: threading.Event, pacing: Pacing,
                 new_physics: Callable[[], Physics], *, world: str = DEFAULT_WORLD,
                 limits: WheelLimits | None = None, realism: Realism | None = None):
        super().__init__("sim", bus, keys, stop)
        self.pacing = pacing
        self.timebase = pacing.timebase
        self.limits = limits or WheelLimits()
        self.world = world
        self.new_physics = new_physics
        self.physics = new_physics()
        robot = self.physics.robot
        self.imperfections = Imperfections(realism or Realism(), (robot.radius_left, robot.radius_right))
        self.joint_names = list(robot.joints)
        self.command_timeout_ns = int(pacing.command_timeout_s * 1e9)

        self.epoch = time.time_ns()  # this run of the sim (see StateBatch.epoch)
        self.tick = 0
        self.steps = 0
        self.command = WheelCommand(left=0.0, right=0.0)
        self.command_received_ns: int | None = None
        self.command_stamp_ns = -1  # the newest stamp a received cmd/wheels carried
        self.barrier = LockstepBarrier()
        self.schedule = CommandSchedule()
        self.commanders: set[str] = set()  # participants whose promises carry commands
        self.early: dict[str, Horizon] = {}  # promises that came before their participant's token
        self.wake: dict[str, int] = {}  # participant -> the stamp whose state it wants as soon as it is there
        self.rows = _Rows()
        self.history = BatchHistory(StateBatch)  # the recent batches, for `sim/history`
        self.newest: tuple | None = None  # the newest row, for publishing it again
        self.applied = (0.0, 0.0)  # the wheel rates of the step that ends at the next row
        self.record()  # tick 0, published when the loop starts

        self.state_pub = bus.publisher(keys.state)
        self.clock_pub = bus.publisher(keys.clock)
        self.joint_pub = bus.publisher(keys.joint_states)
        self.truth_pub = bus.publisher(keys.ground_truth)
        self.subscribe(keys.cmd_wheels, WheelCommand, self._on_command)
        self.subscribe_keyed(keys.lockstep_horizons, Horizon, self._on_horizon)
        self.on(ParticipantChange, self._on_participant)
        self.serve(keys.sim_info, None, self._info)
        self.serve(keys.sim_reset, ResetRequest, self._reset)
        self.serve(keys.sim_history, HistoryRequest, self.history.answer)
        self.serve_stats()
        bus.watch_tokens(keys.lockstep_participants, lambda key, alive: self.inbox.put(
            ParticipantChange(key.rsplit("/", 1)[-1], alive)))
        self.on(OtherSim, self._on_other_sim)
        bus.watch_tokens(keys.sims, lambda key, alive: self.inbox.put(OtherSim(int(key.rsplit("/", 1)[-1])))
                         if alive and key != keys.sim_alive(self.epoch) else None)
        bus.declare_token(keys.sim_alive(self.epoch))

    # -- time --------------------------------------------------------------------------

    @property
    def stamp_ns(self) -> int:
        return self.timebase.stamp_ns(self.steps)

    def run(self) -> None:
        p = self.pacing
        self.log.info("running: %g Hz physics, %g Hz control, %s, batches of up to %d ticks",
                      p.physics_hz, p.control_hz, p.describe(), p.batch_ticks)
        wall_start = time.monotonic()
        self.flush()
        while not self.stop.is_set():
            if p.lockstep:
                self._wait_for_participants()
            if p.realtime_factor > 0:  # in lockstep: an upper bound on the pace
                due = wall_start + self.stamp_ns * 1e-9 / p.realtime_factor
                if due > time.monotonic():
                    self.flush()  # nobody waits for a tick in an unsent batch
                self.handle_until(due)
            elif not p.lockstep:
                self.handle_pending()
            if self.stop.is_set():
                break
            self.advance()
        self.flush()
        self.log.info("stopped at tick %d, sim time %.3f s", self.tick, self.stamp_ns * 1e-9)

    def advance(self) -> None:
        """One control period: apply the command, step the physics, record the new state
        (published when the batch is full or the sim is about to wait)."""
        self._apply_command()
        steps = self.timebase.steps_per_tick
        self.physics.step(steps)
        self.steps += steps
        self.tick += 1
        self.record()
        if len(self.rows) >= self.pacing.batch_ticks or self._woken():
            self.flush()

    def _woken(self) -> bool:
        """Has the sim reached a stamp a participant wants the state of at once?"""
        reached = [name for name, stamp in self.wake.items() if stamp <= self.stamp_ns]
        for name in reached:
            del self.wake[name]
        return bool(reached)

    def _wait_for_participants(self) -> None:
        self.handle_pending()
        stamp = self.stamp_ns
        if not self.barrier.empty and not self.barrier.waiting_for(stamp):
            return  # promised: step on without a word
        self.flush()
        deadline = time.monotonic() + self.pacing.lockstep_timeout_s
        repeat_at = time.monotonic() + REPEAT_TICK_AFTER_S
        announced_empty = False
        while not self.stop.is_set():
            if self.barrier.empty:
                # Nobody to wait for: hold time still until a participant joins.
                if not announced_empty:
                    self.log.info("lockstep: waiting for participants at tick %d", self.tick)
                    announced_empty = True
                deadline = time.monotonic() + self.pacing.lockstep_timeout_s
            else:
                late = self.barrier.waiting_for(stamp)
                if not late:
                    return
                if time.monotonic() > repeat_at:
                    # A batch published in the moment a link came up can be missed;
                    # receivers skip a row they already have.
                    self.log.info("lockstep: repeating tick %d for %s", self.tick, ", ".join(late))
                    self.publish_again()
                    repeat_at = time.monotonic() + REPEAT_TICK_AFTER_S
                if time.monotonic() > deadline:
                    raise LockstepStalled(
                        f"lockstep: participant(s) {', '.join(late)} did not answer tick "
                        f"{self.tick} (sim time {stamp * 1e-9:.3f} s) within {self.pacing.lockstep_timeout_s:g} s"
                    )
            self.handle_next(0.05)

    # -- inputs ------------------------------------------------------------------------

    def _on_command(self, command: WheelCommand) -> None:
        if not (math.isfinite(command.left) and math.isfinite(command.right)):
            self.bus.count_malformed("cmd/wheels (non-finite)", f"rates ({command.left}, {command.right}) refused")
            return
        # Unstamped (0) means "now". A stamp far from the sim's time is no command for this
        # run (a forged or stale one would otherwise pin the newest-stamp rule for ever).
        stamp = command.stamp_ns or self.stamp_ns
        if abs(stamp - self.stamp_ns) > COMMAND_STAMP_WINDOW_NS:
            self.bus.count_malformed("cmd/wheels (stamp outside the window)",
                                     f"stamped {stamp * 1e-9:.3f} s at sim time {self.stamp_ns * 1e-9:.3f} s: refused")
            return
        if stamp >= self.command_stamp_ns:  # a late command for an older tick must not win
            self.command = command
            self.command_stamp_ns = stamp
            self.command_received_ns = self.stamp_ns

    def _on_horizon(self, key: str, horizon: Horizon) -> None:
        name = key.rsplit("/", 1)[-1]  # the sender is named by its key, not its payload
        if name not in self.barrier.until:
            # Zenoh keeps order per key, not across keys: a promise can overtake the token
            # it follows. Keep the newest until the token comes (a stranger's never counts).
            self.early[name] = horizon
            return
        if not all(math.isfinite(c.left) and math.isfinite(c.right) for c in horizon.commands):
            self.bus.count_malformed(f"{key} (non-finite rates)", f"a promise of {name} refused whole")
            return
        if horizon.commands:
            self.schedule.add([(c.start_ns, c.left, c.right) for c in horizon.commands], horizon.until_ns)
            self.commanders.add(name)
        if horizon.wake_ns is not None and horizon.wake_ns > self.stamp_ns:
            self.wake[name] = horizon.wake_ns
        self.barrier.promise(name, horizon.until_ns)

    def _on_other_sim(self, other: OtherSim) -> None:
        """Two simulators of one robot would interleave their streams: the younger one
        (the larger epoch) stops, the older one goes on and says so."""
        if other.epoch > self.epoch:
            self.log.error("a second simulator (epoch %d) started for robot %r: it will stop", other.epoch,
                           self.keys.robot)
            return
        raise SecondSimulator(f"another simulator (epoch {other.epoch}) already serves robot {self.keys.robot!r}: "
                              "stopping; give this one another --robot")

    def _on_participant(self, change: ParticipantChange) -> None:
        if change.alive and self.barrier.join(change.name):
            self.log.info("lockstep participant joined: %s", change.name)
            if change.name in self.early:
                self._on_horizon(self.keys.lockstep_horizon(change.name), self.early.pop(change.name))
            # It may have missed the current tick: publish it again (receivers skip a row
            # they already have).
            self.publish_again()
        elif not change.alive and self.barrier.leave(change.name):
            self.log.info("lockstep participant left: %s", change.name)
            self.wake.pop(change.name, None)
            if change.name in self.commanders:
                # Its plan goes with it; the command in force runs into the timeout.
                self.commanders.discard(change.name)
                self.schedule.clear()

    def _apply_command(self) -> None:
        stamp = self.stamp_ns
        scheduled = self.schedule.at(stamp)
        if scheduled is not None:
            self.command = WheelCommand(left=scheduled[0], right=scheduled[1], stamp_ns=stamp)
            self.command_received_ns = stamp
            self.schedule.forget_before(stamp)
        command = self.command
        timed_out = self.command_timeout_ns and (
            self.command_received_ns is None or stamp - self.command_received_ns > self.command_timeout_ns)
        if timed_out and (command.left != 0.0 or command.right != 0.0):
            self.log.warning("no wheel command for %.2f s of sim time: stopping the wheels",
                             self.command_timeout_ns * 1e-9)
            self.command = command = WheelCommand(left=0.0, right=0.0)
        self.applied = self.limits.apply(self.applied, (command.left, command.right),
                                         self.timebase.steps_per_tick / self.pacing.physics_hz)
        self.physics.set_wheel_rates(*self.imperfections.track(*self.applied))

    # -- outputs -----------------------------------------------------------------------

    def record(self) -> None:
        """The state at the current tick as a row of the next batch."""
        true_positions, velocities = self.physics.wheel_states()
        positions = self.imperfections.measure(true_positions)  # what the encoders report
        x, y, theta, v, omega = self.physics.pose()
        self.newest = (self.stamp_ns, self.tick, positions, velocities, (x, y, wrap_angle(theta), v, omega),
                       self.applied, self.physics.contacts())
        self.rows.add(*self.newest)

    def flush(self) -> None:
        """Publish the pending rows as one batch, and the newest on the per-tick keys."""
        if not len(self.rows):
            return
        batch = self.rows.batch(self.joint_names, self.epoch)
        self.history.add(batch, self.state_pub.put(batch))
        self.rows.clear()
        self._publish_per_tick()

    def publish_again(self) -> None:
        """The newest row once more (for a newcomer, or a lost batch): with the rows still
        pending, or else as a batch of one."""
        if not len(self.rows):
            self.rows.add(*self.newest)
        self.flush()

    def _publish_per_tick(self) -> None:
        stamp, tick, positions, velocities, (x, y, theta, v, omega), _applied, contacts = self.newest
        self.joint_pub.put(JointStates(stamp_ns=stamp, name=self.joint_names, position=positions, velocity=velocities))
        self.truth_pub.put(GroundTruth(stamp_ns=stamp, x=x, y=y, theta=theta, v=v, omega=omega, contacts=contacts))
        # Receivers match these by stamp: Zenoh does not keep order across keys.
        self.clock_pub.put(Clock(stamp_ns=stamp, tick=tick, epoch=self.epoch))

    # -- queries -----------------------------------------------------------------------

    def _info(self, _request: None) -> SimInfo:
        p = self.pacing
        return SimInfo(
            robot=self.keys.robot,
            physics_hz=p.physics_hz,
            control_hz=p.control_hz,
            pacing=p.describe(),
            realtime_factor=p.realtime_factor,
            command_timeout_s=self.command_timeout_ns * 1e-9,
            nominal=NominalRobot(radius=NOMINAL_RADIUS, separation=NOMINAL_SEPARATION),
            world=self.world,
            boxes=self.physics.boxes,
            course=COURSE_CORNERS,
            joints=self.joint_names,
        )

    def _reset(self, request: ResetRequest) -> ResetReply:
        if problem := reset_pose_problem(request):
            raise BadRequest(problem)
        if request.fresh_physics:
            # A new PyBullet world: no solver warm start or contact cache carries over,
            # so what follows is the same whatever ran before (deterministic missions).
            # Its encoders restart at zero, bit for bit: reset the odometry with it.
            self.physics.close()
            self.physics = self.new_physics()
            self.imperfections.restart()
        self.physics.place(request.x, request.y, request.theta)
        self.command = WheelCommand(left=0.0, right=0.0)
        self.applied = (0.0, 0.0)  # placed at rest
        self.log.info("robot placed at (%.3f, %.3f, %.3f)", request.x, request.y, request.theta)
        x, y, theta, _v, _omega = self.physics.pose()
        return ResetReply(stamp_ns=self.stamp_ns, x=x, y=y, theta=theta)
