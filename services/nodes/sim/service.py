"""`wheelmesh sim`: the PyBullet simulator as a Zenoh service. It owns time.

Every control period (whole physics steps) it records the state (wheel encoders, the
true pose, what touches the robot, the command applied) as one row, and publishes the
rows as a `state` batch every `--batch` ticks and before it waits for anything, with the
newest row also on the per-tick keys `clock`, `joint_states` and `ground_truth`. A
participant that asks to be woken at a stamp (a closed loop's `wake_ns`) gets the rows
since the last batch at once on `@lockstep/state` when the sim reaches it, and before a
wait on such participants alone: they need them every control period, the other
consumers only at batch rate. Before each step it applies the wheel rates the commanding participant
scheduled for that stamp, else the latest `cmd/wheels`. Pacing:
- real time times a factor (`--realtime-factor 1`, `5`, ...; 0 = as fast as possible);
- lockstep (`--lockstep`): the sim steps every tick stamped below the smallest live
  promise (`@lockstep/horizon/<name>`, shared/core/barrier.py) and waits only there; a
  real-time factor then caps the pace (`--lockstep --realtime-factor 0` runs as fast as
  the participants' promises allow).
How imperfect the robot is (`--realism ideal|lab|rough|FILE.toml`, services/nodes/sim/
realism.py): encoder counts, non-systematic slip in what the encoders report, motor rate
noise, seeded and restarted with every fresh physics world; and the floor: the course's
patches of other friction and a bump (physics: the wheels really slip and climb). The
truth stays exact.
Several robots (`--robots a,b,c` or `--robots 3`) share one world and one clock: each
has its own prefix `wheelmesh/<robot>/`, its own true geometry (`--true-separation b:0.34`)
and start (shared/contract/course.py `start_poses`), its own streams, queries and random
streams; they collide with each other and the boxes (contacts name what touches each);
the lockstep barrier holds every robot's participants.
All PyBullet calls, every input and `sim/reset` are handled on this one thread; the
read-only queries (`sim/info`, `sim/history`, `sim/stats`) on a reader thread at a bounded
cost (shared/mesh/read_queries.py), so no asker can slow the clock.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import msgspec

from services.nodes.sim.physics import Physics
from services.nodes.sim.realism import Imperfections
from shared.contract.course import COURSE_CORNERS, DEFAULT_WORLD
from shared.contract.keys import HOLDING_ONLY_PARTICIPANTS, Keys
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
    rows_after,
)
from shared.contract.params import NOMINAL_RADIUS, NOMINAL_SEPARATION
from shared.contract.realism import Realism
from shared.core.barrier import CommandSchedule, LockstepBarrier
from shared.core.kinematics import wrap_angle
from shared.core.limits import WheelLimits
from shared.core.timebase import Timebase
from shared.mesh.batch_history import BatchHistory
from shared.mesh.bus import BadRequest, Bus, encode
from shared.mesh.node import ConfigError, Node
from shared.mesh.placement import pin_this_thread_alone

COMMAND_STAMP_WINDOW_NS = 10_000_000_000  # a cmd/wheels stamp must be within 10 s of sim time
# Wall s the sim may fall behind its real-time factor and catch up: more (a hold, a slow
# patch), and the pace counts again from the tick it is at. A second then holds at most
# (1 + this) x the factor of sim time.
PACE_SLACK_S = 0.05
REPEAT_TICK_AFTER_S = 1.0  # wall s a lockstep tick waits before it is published again
DEFAULT_BATCH_TICKS = 60  # a second of sim time: docs/results.md, "What was measured to choose the defaults"
log = logging.getLogger("wheelmesh.sim")
RESETS_REMEMBERED = 256  # request ids of applied resets kept to answer a retry (a fleet of 16 asks 16 a mission)
MAX_EARLY_PROMISES = 64  # promises kept for participants whose token has not come (a flood of names is cut here)


@dataclass(frozen=True)
class Pacing:
    physics_hz: float = 240.0
    control_hz: float = 60.0
    realtime_factor: float = 1.0  # 0 = as fast as possible; an upper bound in lockstep
    lockstep: bool = False
    lockstep_timeout_s: float = 10.0  # wall s a participant may leave a tick unanswered before it is dropped
    pause_timeout_s: float = 120.0  # wall s a participant may hold time still on purpose before it is dropped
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
        if self.command_timeout_s < 0 or self.lockstep_timeout_s <= 0 or self.pause_timeout_s <= 0:
            raise ConfigError("--command-timeout must be >= 0, --lockstep-timeout and --pause-timeout > 0")
        if not 1 <= self.batch_ticks <= 10_000:
            raise ConfigError("--batch must be between 1 and 10000 ticks")

    def describe(self) -> str:
        pace = f"real time x{self.realtime_factor:g}" if self.realtime_factor > 0 else "as fast as possible"
        if self.lockstep:
            return f"lockstep, at most {pace}" if self.realtime_factor > 0 else "lockstep"
        return pace


class _Rows:
    """The rows of the next StateBatch: a tuple per tick (one append on the stepping
    thread), turned into columns when a batch is made."""

    FIELDS = ("stamp_ns", "tick", "left_position", "right_position", "left_velocity", "right_velocity",
              "x", "y", "theta", "v", "omega", "command_left", "command_right", "contacts")

    def __init__(self) -> None:
        self._rows: list[tuple] = []

    def __len__(self) -> int:
        return len(self._rows)

    def add(self, stamp_ns: int, tick: int, positions: list[float], velocities: list[float],
            pose: tuple[float, float, float, float, float], applied: tuple[float, float], contacts: list[str]) -> None:
        x, y, theta, v, omega = pose
        self._rows.append((stamp_ns, tick, positions[0], positions[1], velocities[0], velocities[1],
                           x, y, theta, v, omega, applied[0], applied[1], contacts))

    def batch(self, joints: list[str], epoch: int) -> StateBatch:
        """The rows (at least one) as one batch."""
        columns = [list(column) for column in zip(*self._rows, strict=True)]
        return StateBatch(joints=joints, epoch=epoch, **dict(zip(self.FIELDS, columns, strict=True)))

    def clear(self) -> None:
        self._rows.clear()


class SecondSimulator(RuntimeError):
    """Another simulator serves the same robot name."""


@dataclass(frozen=True)
class OtherSim:
    """Another simulator's token appeared for one of our robots (its epoch)."""

    epoch: int
    robot: str


@dataclass(frozen=True)
class ParticipantChange:
    """A lockstep participant's liveliness token appeared or vanished (its barrier name,
    the index of its robot)."""

    name: str
    robot: int
    alive: bool


def _rows(batch: StateBatch) -> int:
    return len(batch.stamp_ns)


def token_epoch(token: str) -> int | None:
    tail = token.rsplit("/", 1)[-1]
    return int(tail) if tail.isdigit() else None


class SimRobot:
    """One robot of the world as the mesh sees it: its keys, the commands it takes (a
    schedule from its commanding participant, else its latest `cmd/wheels`), what its
    encoders measure, and the rows it publishes."""

    def __init__(self, index: int, keys: Keys, bus: Bus, joints: list[str], imperfections: Imperfections):
        self.index = index
        self.keys = keys
        self.joint_names = joints
        self.imperfections = imperfections
        self.command = WheelCommand(left=0.0, right=0.0)
        self.command_received_ns: int | None = None
        self.command_stamp_ns = -1  # the newest stamp a received cmd/wheels carried
        self.schedule = CommandSchedule()
        self.commanders: set[str] = set()  # participants whose promises carry commands
        self.rows = _Rows()  # not yet sent on `state`
        self.unwoken = _Rows()  # not yet sent on `@lockstep/state`
        self.woken_since_flush = False
        self.history = BatchHistory(StateBatch)  # the recent batches, for `sim/history`
        self.history_until = -1  # the newest stamp in it: a row goes out twice, and in it once
        self.newest: tuple | None = None  # the newest row, for publishing it again
        self.applied = (0.0, 0.0)  # the wheel rates of the step that ends at the next row
        self.state_pub = bus.publisher(keys.state)
        self.woken_pub = bus.publisher(keys.lockstep_state)
        self.clock_pub = bus.publisher(keys.clock)
        self.joint_pub = bus.publisher(keys.joint_states)
        self.truth_pub = bus.publisher(keys.ground_truth)

    @property
    def name(self) -> str:
        return self.keys.robot

    def stand_still(self) -> None:
        """Placed at rest: no command in force, none being ramped."""
        self.command = WheelCommand(left=0.0, right=0.0)
        self.applied = (0.0, 0.0)


class Simulator(Node):
    """The world's clock and physics, one `SimRobot` per robot. In a world of one the
    lockstep participants are named as they call themselves (`controller`); in a fleet,
    by robot (`a/controller`), and the barrier covers them all."""

    def __init__(self, bus: Bus, keys: Keys | list[Keys], stop: threading.Event, pacing: Pacing,
                 new_physics: Callable[[], Physics], *, world: str = DEFAULT_WORLD,
                 limits: WheelLimits | None = None, realism: Realism | None = None):
        fleet = [keys] if isinstance(keys, Keys) else list(keys)
        super().__init__("sim", bus, fleet[0], stop)
        self.pacing = pacing
        self.stepping_core: int | None = None  # a core of its own for the stepping thread (placement.py)
        self.timebase = pacing.timebase
        self.limits = limits or WheelLimits()
        self.world = world
        self.new_physics = new_physics
        self.physics = new_physics()
        if len(self.physics.robots) != len(fleet):
            raise ValueError(f"{len(fleet)} robot names for a world of {len(self.physics.robots)} robots")
        self.command_timeout_ns = int(pacing.command_timeout_s * 1e9)

        self.epoch = time.time_ns()  # this run of the sim (see StateBatch.epoch)
        self.tick = 0
        self.steps = 0
        self.stamp_ns = 0  # sim time after `steps` (kept beside it: read a few times every tick)
        self.tick_s = self.timebase.steps_per_tick / pacing.physics_hz  # sim s of one tick
        self.barrier = LockstepBarrier()
        self.early: dict[str, Horizon] = {}  # promises that came before their participant's token
        self.wake: dict[str, int] = {}  # participant -> the stamp whose state it wants as soon as it is there
        # Participants that ask to be woken (a closed loop): they follow `@lockstep/state`,
        # so a wait on them alone sends the rows there instead of a `state` batch to all.
        self.woken_followers: set[str] = set()
        self.pausing: set[str] = set()  # participants holding time still on purpose (Horizon.paused)
        self.dropped: set[str] = set()  # participants that left a tick unanswered too long; a promise readmits them
        # The replies of the resets applied lately, by request id: a retry (its first reply
        # came too late) is answered, not applied again.
        self.resets_applied: OrderedDict[str, ResetReply] = OrderedDict()
        realism = realism or Realism()
        self.robots: list[SimRobot] = []
        for index, (robot_keys, body) in enumerate(zip(fleet, self.physics.robots, strict=True)):
            # Each robot its own random streams: the seed's for the first (a world of one
            # is what it always was), the next seeds for the others.
            noise = Imperfections(msgspec.structs.replace(realism, seed=realism.seed + index),
                                  (body.robot.radius_left, body.robot.radius_right))
            self.robots.append(SimRobot(index, robot_keys, bus, list(body.robot.joints), noise))
        self.by_prefix = {robot.keys.prefix: robot for robot in self.robots}
        for robot in self.robots:
            self.record(robot)  # tick 0, published when the loop starts

        self.on(ParticipantChange, self._on_participant)
        self.on(OtherSim, self._on_other_sim)
        for robot in self.robots:
            k = robot.keys
            self.subscribe_keyed(k.cmd_wheels, WheelCommand, self._on_command)
            self.subscribe_keyed(k.lockstep_horizons, Horizon, self._on_horizon)
            # Reads off the physics thread (they cost their askers, not the clock); a reset on it.
            self.serve_read(k.sim_info, None, lambda _request, robot=robot: self._info(robot))
            self.serve_read(k.sim_history, HistoryRequest, robot.history.answer, rows=_rows,
                            estimate=robot.history.rows_after)
            self.serve_read(k.stats(self.name), None, self._stats)
            self.serve(k.sim_reset, ResetRequest, lambda request, robot=robot: self._reset(robot, request))
            bus.watch_tokens(k.lockstep_participants, lambda key, alive, robot=robot: self.inbox.put(
                ParticipantChange(self._participant(robot, key.rsplit("/", 1)[-1]), robot.index, alive)))
            bus.watch_tokens(k.sims, lambda key, alive, k=k: self.inbox.put(
                OtherSim(token_epoch(key), k.robot)) if alive and key != k.sim_alive(self.epoch)
                and token_epoch(key) is not None else None)
            bus.declare_token(k.sim_alive(self.epoch))

    def _participant(self, robot: SimRobot, name: str) -> str:
        return name if len(self.robots) == 1 else f"{robot.name}/{name}"

    # -- time --------------------------------------------------------------------------

    def run(self) -> None:
        p = self.pacing
        self.log.info("running: %g Hz physics, %g Hz control, %s, batches of up to %d ticks; robots %s",
                      p.physics_hz, p.control_hz, p.describe(), p.batch_ticks,
                      ", ".join(robot.name for robot in self.robots))
        pace_wall, pace_stamp = time.monotonic(), self.stamp_ns  # where the pace counts from
        self.flush()
        self.reads.start()
        if self.stepping_core is not None:  # after every thread of ours has started: they stay off it
            pin_this_thread_alone(self.stepping_core)
        while not self.stop.is_set():
            if p.lockstep:
                self._wait_for_participants()
            if p.realtime_factor > 0:  # in lockstep: an upper bound on the pace
                due = pace_wall + (self.stamp_ns - pace_stamp) * 1e-9 / p.realtime_factor
                now = time.monotonic()
                if now - due > PACE_SLACK_S:
                    # Behind (held by a participant, paused, a slow host): the pace counts
                    # again from here, so no second after a hold runs above the factor.
                    pace_wall, pace_stamp, due = now - PACE_SLACK_S, self.stamp_ns, now - PACE_SLACK_S
                if due > now:
                    self.flush()  # nobody waits for a tick in an unsent batch
                self.handle_until(due)
            elif not p.lockstep:
                self.handle_pending()
            if self.stop.is_set():
                break
            self.advance()
        self.flush()
        self.log.info("stopped at tick %d, sim time %.3f s", self.tick, self.stamp_ns * 1e-9)
        # A reply under way ends before the session closes under it: a reader thread left
        # inside Zenoh's reply as the interpreter ends aborts the process (SIGABRT, "FATAL:
        # exception not rethrown"; seen at every stop after a read flood).
        self.reads.join()

    def advance(self) -> None:
        """One control period: apply the commands, step the physics, record the new state
        (published when the batch is full or the sim is about to wait)."""
        for robot in self.robots:
            self._apply_command(robot)
        steps = self.timebase.steps_per_tick
        self.physics.step(steps)
        self.steps += steps
        self.stamp_ns = self.timebase.stamp_ns(self.steps)
        self.tick += 1
        for robot in self.robots:
            self.record(robot)
        if self._woken():
            self.publish_woken()
        if len(self.robots[0].rows) >= self.pacing.batch_ticks:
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
        if not self.barrier.empty and self.barrier.reach() > stamp:
            return  # promised: step on without a word
        self.before_waiting([] if self.barrier.empty else self.barrier.waiting_for(stamp))
        since = time.monotonic()  # the wait's start, or when its late participants last changed
        repeat_at = since + REPEAT_TICK_AFTER_S
        announced_empty = False
        waited_for: list[str] = []
        while not self.stop.is_set():
            if self.barrier.empty:
                # Nobody to wait for: hold time still until a participant joins. One that
                # joins (again) gets the whole bound from then: a controller back after a
                # 40 s cut was dropped 5 ms after it joined, its old wait counted.
                waited_for = []
                if not announced_empty:
                    self.log.info("lockstep: waiting for participants at tick %d", self.tick)
                    announced_empty = True
            else:
                late = self.barrier.waiting_for(stamp)
                if not late:
                    return
                if late != waited_for:
                    waited_for, since = late, time.monotonic()
                if time.monotonic() > repeat_at:
                    # A batch published in the moment a link came up can be missed;
                    # receivers skip a row they already have.
                    self.log.info("lockstep: repeating tick %d for %s", self.tick, ", ".join(late))
                    self.publish_again()
                    repeat_at = time.monotonic() + REPEAT_TICK_AFTER_S
                # Held on purpose (a mission setting up, a controller waiting for its
                # odometry) is a pause with a longer bound than a stall.
                pause = set(late) <= self.pausing
                bound = self.pacing.pause_timeout_s if pause else self.pacing.lockstep_timeout_s
                if time.monotonic() - since > bound:
                    where = f"tick {self.tick} (sim time {stamp * 1e-9:.3f} s)"
                    self._drop(late, f"held time still at {where} for {bound:g} s" if pause else
                               f"did not answer {where} within {bound:g} s")
                    waited_for = []
                    continue
            self.handle_next(0.05)

    def before_waiting(self, late: list[str]) -> None:
        """What goes out before the sim waits on `late`: the rows they asked to be woken
        for, when they all follow `@lockstep/state` (a closed loop: everyone else gets the
        rows at batch rate); else every pending row as a `state` batch."""
        if late and set(late) <= self.woken_followers:
            self.publish_woken()
        else:
            self.flush()

    def _drop(self, names: list[str], why: str) -> None:
        """Participants that hold time too long leave the barrier (one line); a promise of
        theirs beyond the current tick brings them back."""
        self.log.error("lockstep: participant(s) %s %s: dropped from the lockstep until they promise again",
                       ", ".join(names), why)
        for name in names:
            self.barrier.leave(name)
            self.wake.pop(name, None)
            self.woken_followers.discard(name)
            self.pausing.discard(name)
            self.dropped.add(name)

    # -- inputs ------------------------------------------------------------------------

    def _robot_of(self, key: str) -> SimRobot:
        """The robot a key of ours belongs to (we subscribe under our robots' prefixes only)."""
        return self.by_prefix["/".join(key.split("/", 2)[:2])]

    def _on_command(self, key: str, command: WheelCommand) -> None:
        robot = self._robot_of(key)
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
        if stamp >= robot.command_stamp_ns:  # a late command for an older tick must not win
            robot.command = command
            robot.command_stamp_ns = stamp
            robot.command_received_ns = self.stamp_ns

    def _on_horizon(self, key: str, horizon: Horizon) -> None:
        robot = self._robot_of(key)
        # The sender is named by its key, not its payload.
        name = self._participant(robot, key.rsplit("/", 1)[-1])
        if not all(math.isfinite(c.left) and math.isfinite(c.right) for c in horizon.commands):
            self.bus.count_malformed(f"{key} (non-finite rates)", f"a promise of {name} refused whole")
            return
        if horizon.commands and key.rsplit("/", 1)[-1] in HOLDING_ONLY_PARTICIPANTS:
            self.bus.count_malformed(f"{key} (commands)", f"{name} may only hold time: its promise refused whole")
            return
        if name in self.dropped and horizon.until_ns > self.stamp_ns:
            self.dropped.discard(name)
            self.barrier.join(name)
            self.log.info("lockstep participant %s answers again: back in the lockstep", name)
        if name not in self.barrier.until:
            # Zenoh keeps order per key, not across keys: a promise can overtake the token
            # it follows. Keep the newest until the token comes (a stranger's never counts),
            # for a bounded number of names.
            self.early.pop(name, None)
            self.early[name] = horizon
            if len(self.early) > MAX_EARLY_PROMISES:
                del self.early[next(iter(self.early))]
            return
        if horizon.commands:
            robot.schedule.add([(c.start_ns, c.left, c.right) for c in horizon.commands], horizon.until_ns)
            robot.commanders.add(name)
        if horizon.wake_ns is not None:
            self.woken_followers.add(name)
            if horizon.wake_ns > self.stamp_ns:
                self.wake[name] = horizon.wake_ns
        else:  # (a closed loop gone idle follows `state` again: it is flushed when the sim waits on it)
            self.woken_followers.discard(name)
        if horizon.paused:
            self.pausing.add(name)
        else:
            self.pausing.discard(name)
        self.barrier.promise(name, horizon.until_ns)

    def _on_other_sim(self, other: OtherSim) -> None:
        """Two simulators of one robot would interleave their streams. The younger one
        (the larger epoch) refuses to start when it sees this one answer; should two start
        at once, the younger stops, but only while it has no clients yet and only for a
        simulator that answers `sim/info` with that epoch (a forged or stale token is said
        and ignored): a running sim with clients is never stopped by a newcomer's token."""
        if other.epoch > self.epoch:
            self.log.error("a second simulator (epoch %d) started for robot %r: it will stop", other.epoch,
                           other.robot)
            return
        answering = {info.epoch for info in self.bus.request_all(Keys(other.robot).sim_info, None, SimInfo)}
        clients = not self.barrier.empty or any(robot.command_received_ns is not None for robot in self.robots)
        if other.epoch not in answering or clients:
            why = "this one has clients" if other.epoch in answering else "nothing answers for it"
            self.log.error("a token of another simulator (epoch %d) for robot %r: ignored (%s)", other.epoch,
                           other.robot, why)
            return
        raise SecondSimulator(f"another simulator (epoch {other.epoch}) already serves robot {other.robot!r}: "
                              "stopping; give this one another --robot")

    def _on_participant(self, change: ParticipantChange) -> None:
        robot = self.robots[change.robot]
        if change.alive and self.barrier.join(change.name):
            self.log.info("lockstep participant joined: %s", change.name)
            if change.name in self.early:
                self._on_horizon(robot.keys.lockstep_horizon(change.name.rsplit("/", 1)[-1]),
                                 self.early.pop(change.name))
            # It may have missed the current tick: publish it again (receivers skip a row
            # they already have).
            self.publish_again()
        elif not change.alive and (self.barrier.leave(change.name) or change.name in self.dropped):
            self.dropped.discard(change.name)
            self.early.pop(change.name, None)
            self.log.info("lockstep participant left: %s", change.name)
            self.wake.pop(change.name, None)
            self.woken_followers.discard(change.name)
            self.pausing.discard(change.name)
            if change.name in robot.commanders:
                # Its plan goes with it; the command in force runs into the timeout.
                robot.commanders.discard(change.name)
                robot.schedule.clear()

    def _apply_command(self, robot: SimRobot) -> None:
        stamp = self.stamp_ns
        scheduled = robot.schedule.at(stamp)
        if scheduled is not None:
            robot.command = WheelCommand(left=scheduled[0], right=scheduled[1], stamp_ns=stamp)
            robot.command_received_ns = stamp
            robot.schedule.forget_before(stamp)
        command = robot.command
        timed_out = self.command_timeout_ns and (
            robot.command_received_ns is None or stamp - robot.command_received_ns > self.command_timeout_ns)
        if timed_out and (command.left != 0.0 or command.right != 0.0):
            self.log.warning("no wheel command for %.2f s of sim time: stopping the wheels of %s",
                             self.command_timeout_ns * 1e-9, robot.name)
            robot.command = command = WheelCommand(left=0.0, right=0.0)
        robot.applied = self.limits.apply(robot.applied, (command.left, command.right), self.tick_s)
        self.physics.robots[robot.index].set_wheel_rates(*robot.imperfections.track(*robot.applied))

    # -- outputs -----------------------------------------------------------------------

    def record(self, robot: SimRobot) -> None:
        """A robot's state at the current tick as a row of its next batch."""
        body = self.physics.robots[robot.index]
        true_positions, velocities = body.wheel_states()
        positions = robot.imperfections.measure(true_positions)  # what the encoders report
        x, y, theta, v, omega = body.pose()
        robot.newest = (self.stamp_ns, self.tick, positions, velocities, (x, y, wrap_angle(theta), v, omega),
                        robot.applied, body.contacts())
        robot.rows.add(*robot.newest)
        robot.unwoken.add(*robot.newest)

    def flush(self) -> None:
        """Publish each robot's pending rows as one batch, and its newest on the per-tick keys."""
        # A closed loop follows `@lockstep/state` (it asked to be woken in this batch, or
        # waits to be): the rows it has not had there stay for the next woken batch, so
        # that they come in order on one key. Had they come only in this batch, on another
        # key, they could arrive after the next woken rows (Zenoh keeps order per key; each
        # subscription hands over on a thread of its own), and the odometry would fetch
        # them from the history: a query on the critical path, 8 to 37 times a closed-loop
        # lap, each queued behind any read flood.
        following = bool(self.wake)
        for robot in self.robots:
            if not (following or robot.woken_since_flush):
                robot.unwoken.clear()
            robot.woken_since_flush = False
            if not len(robot.rows):
                continue
            batch = robot.rows.batch(robot.joint_names, self.epoch)
            self._keep(robot, batch, robot.state_pub.put(batch))
            robot.rows.clear()
            self._publish_per_tick(robot)

    def publish_woken(self) -> None:
        """Each robot's rows not sent yet on `@lockstep/state`, for those that asked to be
        woken (the odometry and a closed loop); they go on `state` too, in its next batch,
        so every other consumer gets them at batch rate. In a closed loop this is what goes
        out every control period: about a third of the deliveries a `state` batch and the
        per-tick keys to every consumer cost."""
        for robot in self.robots:
            if len(robot.unwoken):
                batch = robot.unwoken.batch(robot.joint_names, self.epoch)
                # In the history at once: an odometry restarted meanwhile fetches them from there.
                self._keep(robot, batch, robot.woken_pub.put(batch))
                robot.unwoken.clear()
                robot.woken_since_flush = True

    @staticmethod
    def _keep(robot: SimRobot, batch: StateBatch, payload: bytes) -> None:
        """The rows of a batch just published that the history lacks, into it."""
        if batch.stamp_ns[0] > robot.history_until:
            robot.history.add(batch, payload)
        elif batch.stamp_ns[-1] > robot.history_until:
            rest = rows_after([batch], robot.history_until, len(batch.stamp_ns))
            robot.history.add(rest, encode(rest))
        else:
            return
        robot.history_until = batch.stamp_ns[-1]

    def publish_again(self) -> None:
        """The newest rows once more (for a newcomer, or a lost batch): with the rows still
        pending, or else as a batch of one."""
        for robot in self.robots:
            if not len(robot.rows):
                robot.rows.add(*robot.newest)
        self.flush()

    def _publish_per_tick(self, robot: SimRobot) -> None:
        stamp, tick, positions, velocities, (x, y, theta, v, omega), _applied, contacts = robot.newest
        robot.joint_pub.put(JointStates(stamp_ns=stamp, name=robot.joint_names, position=positions,
                                        velocity=velocities))
        robot.truth_pub.put(GroundTruth(stamp_ns=stamp, x=x, y=y, theta=theta, v=v, omega=omega, contacts=contacts))
        # Receivers match these by stamp: Zenoh does not keep order across keys.
        robot.clock_pub.put(Clock(stamp_ns=stamp, tick=tick, epoch=self.epoch))

    # -- queries -----------------------------------------------------------------------

    def _info(self, robot: SimRobot) -> SimInfo:
        p = self.pacing
        return SimInfo(
            robot=robot.name,
            physics_hz=p.physics_hz,
            control_hz=p.control_hz,
            pacing=p.describe(),
            realtime_factor=p.realtime_factor,
            command_timeout_s=self.command_timeout_ns * 1e-9,
            nominal=NominalRobot(radius=NOMINAL_RADIUS, separation=NOMINAL_SEPARATION),
            world=self.world,
            boxes=self.physics.boxes,
            course=COURSE_CORNERS,
            joints=robot.joint_names,
            robots=[r.name for r in self.robots],
            floor=self.physics.floor,
            epoch=self.epoch,
        )

    def _reset(self, robot: SimRobot, request: ResetRequest) -> ResetReply:
        if problem := reset_pose_problem(request):
            raise BadRequest(problem)
        applied = self.resets_applied.get(request.request_id) if request.request_id else None
        if applied is not None:
            self.log.info("robot %s: reset %s asked again, applied once", robot.name, request.request_id)
            return applied
        reply = self._apply_reset(robot, request)
        if request.request_id:
            self.resets_applied[request.request_id] = reply
            while len(self.resets_applied) > RESETS_REMEMBERED:
                self.resets_applied.popitem(last=False)
        return reply

    def _apply_reset(self, robot: SimRobot, request: ResetRequest) -> ResetReply:
        if request.fresh_physics:
            # A new PyBullet world: no solver warm start or contact cache carries over,
            # so what follows is the same whatever ran before (deterministic missions).
            # Every robot's encoders restart at zero, bit for bit, each robot at its start:
            # reset their odometry with it.
            self.physics.close()
            self.physics = self.new_physics()
            for each in self.robots:
                each.imperfections.restart()
                each.stand_still()
        self.physics.place(robot.index, request.x, request.y, request.theta)
        robot.stand_still()
        self.log.info("robot %s placed at (%.3f, %.3f, %.3f)%s", robot.name, request.x, request.y, request.theta,
                      " in a fresh world" if request.fresh_physics else "")
        x, y, theta, _v, _omega = self.physics.robots[robot.index].pose()
        return ResetReply(stamp_ns=self.stamp_ns, x=x, y=y, theta=theta)
