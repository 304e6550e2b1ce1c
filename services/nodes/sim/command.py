"""`wheelmesh sim`'s command line: its flags, each checked where it enters (a bad one stops
with one line), and the start of the simulator (services/nodes/sim/service.py) they
describe; it refuses to start beside another simulator that serves the same robot."""

from __future__ import annotations

import argparse
import logging
import math
import os

import msgspec

from services.nodes.sim.physics import Physics
from services.nodes.sim.robot import TrueRobot
from services.nodes.sim.service import Pacing, SecondSimulator, Simulator, token_epoch
from shared.contract.course import DEFAULT_WORLD, WORLDS, floor_features, start_poses
from shared.contract.keys import Keys, robot_names
from shared.contract.messages import SimInfo
from shared.contract.params import NOMINAL_RADIUS, NOMINAL_SEPARATION
from shared.contract.realism import PRESETS, Realism, load_realism
from shared.core.limits import WheelLimits
from shared.mesh.bus import Bus
from shared.mesh.node import ConfigError, ServiceContext, add_service_arguments

log = logging.getLogger("wheelmesh.sim")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    defaults = Pacing()
    sim = parser.add_argument_group("simulation")
    sim.add_argument("--gui", action="store_true", help="open PyBullet's window (default: headless DIRECT)")
    sim.add_argument("--pin-core", type=int, default=None, metavar="CORE",
                     help="step on this CPU core alone, the sim's other threads on the rest (`up` passes it when "
                          "the machine has two cores or more; shared/mesh/placement.py)")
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
                     help="wall seconds a participant may leave a tick unanswered before it is dropped from the "
                          "lockstep (it rejoins with its next promise)")
    sim.add_argument("--pause-timeout", type=float, default=defaults.pause_timeout_s,
                     help="wall seconds a participant may hold time still on purpose (a mission setting up, a closed "
                          "loop waiting for its odometry) before it is dropped")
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
                       help="m^2 per m: variance of a wheel's measured travel per metre rolled (both wheels)")
    noise.add_argument("--slip-left", type=float, default=None, help="m^2 per m, the left wheel's alone")
    noise.add_argument("--slip-right", type=float, default=None, help="m^2 per m, the right wheel's alone")
    noise.add_argument("--motor-noise", type=float, default=None, help="relative std of a motor's rate, per tick")
    noise.add_argument("--floor-patches", choices=("on", "off"), default=None,
                       help="the course's patches of other friction (a slippery corner, a damp strip)")
    noise.add_argument("--bump", type=float, default=None, metavar="M",
                       help="the height of a bump across the course's last leg (0: none)")
    noise.add_argument("--noise-seed", type=int, default=None, help="seed of the random streams")
    sim.add_argument("--robots", default=None, metavar="N|A,B,...",
                     help="several robots in one world: a count (<robot>1 ... <robot>N) or names; each under its "
                          "own prefix wheelmesh/<name>/, starting at its own corner of the course (default: --robot "
                          "alone)")
    truth = parser.add_argument_group(
        "the robots' true geometry (never read by the estimators); [ROBOT:]VALUE, repeatable: without ROBOT for "
        "every robot, e.g. --true-separation 0.33 --true-separation b:0.34")
    for flag, default, unit in (("--true-radius-left", NOMINAL_RADIUS, "m"),
                                ("--true-radius-right", NOMINAL_RADIUS, "m"),
                                ("--true-separation", NOMINAL_SEPARATION, "m"),
                                ("--wheel-torque-limit", TrueRobot.wheel_torque_limit, "N m")):
        truth.add_argument(flag, action="append", default=[], metavar="[ROBOT:]VALUE",
                           help=f"{unit} (default {default:g})")


def run(args: argparse.Namespace) -> int:
    pacing = Pacing(physics_hz=args.physics_hz, control_hz=args.control_hz, realtime_factor=args.realtime_factor,
                    lockstep=args.lockstep, lockstep_timeout_s=args.lockstep_timeout,
                    pause_timeout_s=args.pause_timeout,
                    command_timeout_s=args.command_timeout, batch_ticks=args.batch)
    pacing.validate()
    try:
        names = robot_names(args.robots, args.robot)
        starts = start_poses(args.world, len(names))
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    robots = true_robots(args, names)
    limits = WheelLimits(args.max_wheel_rate, args.max_wheel_acceleration)
    try:
        limits.validate()
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    realism = realism_from_args(args)
    if args.pin_core is not None and (args.pin_core not in os.sched_getaffinity(0)
                                      or len(os.sched_getaffinity(0)) < 2):
        raise ConfigError(f"--pin-core {args.pin_core}: this process may use cores "
                          f"{sorted(os.sched_getaffinity(0))}; it needs that one and another")
    args.robot = names[0]  # the session's own keys: the first robot's
    fleet = [Keys(name) for name in names]
    with ServiceContext(args, "sim", hub=True) as ctx:
        for keys in fleet:
            if running := running_simulator(ctx.bus, keys):
                raise ConfigError(f"another simulator already serves robot {keys.robot!r} ({running}); "
                                  "give this one another --robot")
        poses = [(start.x, start.y, start.theta) for start in starts]
        floor = floor_features(args.world, realism.floor_patches, realism.bump)
        simulator = Simulator(ctx.bus, fleet, ctx.stop, pacing,
                              lambda: Physics(robots, physics_hz=pacing.physics_hz, gui=args.gui, world=args.world,
                                              names=names, starts=poses, floor=floor),
                              world=args.world, limits=limits, realism=realism)
        simulator.stepping_core = args.pin_core
        try:
            simulator.run()
        except SecondSimulator as exc:
            simulator.log.error("%s", exc)
            return 1
        finally:
            simulator.physics.close()
    return 0


def running_simulator(bus: Bus, keys: Keys) -> str | None:
    """The token of a simulator that serves `keys.robot` now, or None. A token counts only
    when its simulator answers `sim/info` with that epoch: a stale or forged one is no
    reason to refuse to start (said in one line)."""
    tokens = bus.tokens(keys.sims)
    if not tokens:
        return None
    answering = {info.epoch for info in bus.request_all(keys.sim_info, None, SimInfo)}
    for token in tokens:
        if token_epoch(token) in answering:
            return token
    log.warning("ignoring %s: no simulator answers for %s", ", ".join(tokens), "it" if len(tokens) == 1 else "them")
    return None


def true_robots(args: argparse.Namespace, names: list[str]) -> list[TrueRobot]:
    """Each robot's true geometry from the `--true-*` flags ([ROBOT:]VALUE: the later wins)."""
    fields = {"radius_left": args.true_radius_left, "radius_right": args.true_radius_right,
              "separation": args.true_separation, "wheel_torque_limit": args.wheel_torque_limit}
    values: dict[str, dict[str, float]] = {name: {} for name in names}
    for field_name, given in fields.items():
        flag = "--" + ("true-" if field_name != "wheel_torque_limit" else "") + field_name.replace("_", "-")
        for item in given:
            robot, _, text = item.rpartition(":")
            if robot and robot not in values:
                raise ConfigError(f"{flag} {item}: no robot {robot!r} (robots: {', '.join(names)})")
            try:
                value = float(text)
            except ValueError:
                raise ConfigError(f"{flag} {item}: {text!r} is not a number") from None
            if not math.isfinite(value):
                raise ConfigError(f"{flag} {item}: must be finite")
            for name in [robot] if robot else names:
                values[name][field_name] = value
    robots = []
    for name in names:
        robot = TrueRobot(**values[name])
        try:
            robot.validate()
        except ValueError as exc:
            raise ConfigError(f"true robot {name}: {exc}") from exc
        robots.append(robot)
    return robots


def realism_from_args(args: argparse.Namespace) -> Realism:
    """The preset or file of `--realism`, with the fields its own flags give."""
    try:
        realism = load_realism(args.realism)
        changes = {field: value for field, value in (
            ("encoder_counts", args.encoder_counts), ("slip_left", args.slip), ("slip_right", args.slip),
            ("slip_left", args.slip_left), ("slip_right", args.slip_right), ("motor_noise", args.motor_noise),
            ("floor_patches", None if args.floor_patches is None else args.floor_patches == "on"),
            ("bump", args.bump), ("seed", args.noise_seed)) if value is not None}
        realism = msgspec.structs.replace(realism, **changes)
        realism.validate()
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    return realism
