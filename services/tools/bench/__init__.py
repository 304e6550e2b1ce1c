"""`wheelmesh bench`: where wheelmesh stands, measured side by side in one run.

One module per section, each with its typed figures (msgspec structs), the measurement
and its printer:

- `messaging`: the typed bus against bare zenoh-python between two processes;
- `overhead`: the mesh against the bare loop, open and closed loop, the CPU per tick per
  service, and the cost's growth with the laps; `placement`: each mode unplaced and placed;
- `odometry`: the seed's odometry against ours on one joint-state stream;
- `secure`: the same laps on a plain and on a secure mesh;
- `calibration_noise`: least squares' spread and UMBmark over seeded noisy calibrations;
- `consistency`: NEES of seeded noisy laps (again with calibrate's k, after
  `calibration_noise`);
- `fleet`: one lap of 1 to 8 robots in one world;
- `ros2`: the ROS 2 bridge's added latency and losses;
- `sim_tick`: the sim's own Python per tick beside PyBullet's step, in one process;
- `hosts`: laps across three emulated hosts against delay and loss (as root);
- `reads`: a closed-loop lap alone and beside a reader flooding `sim/history`;
- `soak`: every service's resident memory over a 40-lap mission;
- `census`: every key's puts and deliveries per tick over a closed-loop lap.

Every flag is checked before the first run; `--only SECTION` runs some; each section's
figures are written to bench.json as it finishes, so a late failure loses nothing. Not
part of the tests: figures, not pass/fail.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import msgspec

from services.tools.bench import (
    calibration_noise,
    census,
    consistency,
    fleet,
    hosts,
    messaging,
    odometry,
    overhead,
    reads,
    ros2,
    secure,
    sim_tick,
    soak,
)
from services.tools.bench.calibration_noise import CalibrationNoise
from services.tools.bench.census import Census
from services.tools.bench.consistency import Consistency
from services.tools.bench.fleet import FleetRun
from services.tools.bench.hosts import Hosts
from services.tools.bench.meshes import Machine, machine
from services.tools.bench.messaging import Messaging
from services.tools.bench.odometry import OdometryAccuracy
from services.tools.bench.overhead import FailedRun, Growth, OverheadRun
from services.tools.bench.reads import ReadFlood
from services.tools.bench.ros2 import Ros2Bridge
from services.tools.bench.secure import SecureAgainstPlain
from services.tools.bench.sim_tick import SimTick
from services.tools.bench.soak import Soak
from shared.contract.course import MAX_ROBOTS
from shared.core.goal_executor import CLOSED_LOOP, OPEN_LOOP
from shared.mesh.node import ConfigError

SECTIONS = ("messaging", "overhead", "placement", "odometry", "secure", "calibration_noise", "consistency", "fleet",
            "ros2", "sim_tick", "hosts", "reads", "soak", "census")


class BenchResults(msgspec.Struct, omit_defaults=True):
    """bench.json: the machine, and the figures of each section that ran."""
    machine: Machine
    messaging: Messaging | None = None
    overhead: list[OverheadRun] | None = None
    growth: Growth | None = None
    placement: list[OverheadRun | FailedRun] | None = None
    odometry: OdometryAccuracy | None = None
    secure: SecureAgainstPlain | None = None
    calibration_noise: CalibrationNoise | None = None
    consistency: Consistency | None = None
    consistency_calibrated: Consistency | None = None
    fleet: list[FleetRun] | None = None
    ros2: Ros2Bridge | None = None
    ros2_skipped: str | None = None
    sim_tick: SimTick | None = None
    hosts: Hosts | None = None
    reads: ReadFlood | None = None
    soak: Soak | None = None
    census: Census | None = None


class Plan(msgspec.Struct, frozen=True):
    """The flags, checked and parsed before anything runs."""
    sections: tuple[str, ...]
    laps: tuple[int, ...]
    closed_loop_laps: tuple[int, ...]
    placement_laps: int
    placed: bool
    messages: int
    pings: int
    calibration_seeds: int
    consistency_runs: int
    consistency_laps: int
    secure_laps: int
    secure: Path | None
    fleets: tuple[int, ...]
    ros2_laps: int
    soak_laps: int
    output: Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--laps", default="1,2,5,10", help="lap counts for the open-loop overhead and growth runs")
    parser.add_argument("--closed-loop-laps", default="1,10", help="lap counts for the closed-loop overhead runs")
    parser.add_argument("--placement-laps", type=int, default=10,
                        help="laps of the placement section: each mode placed and unplaced, with the bare loop")
    parser.add_argument("--placement", choices=("auto", "off"), default="off",
                        help="the meshes of the other sections: the sim's stepping thread on a core of its own "
                             "(auto, as `up --placement auto`) or not (off, the default, as `up`)")
    parser.add_argument("--messages", type=int, default=200_000,
                        help="messages per throughput run (20,000 lasted 0.1 s on 2 cores: too short to compare)")
    parser.add_argument("--pings", type=int, default=2000, help="round trips per latency run")
    parser.add_argument("--calibration-seeds", type=int, default=10,
                        help="seeded noisy calibrations for the repeatability of least squares")
    parser.add_argument("--consistency-runs", type=int, default=30,
                        help="seeded lab-preset laps for the odometry's consistency (NEES)")
    parser.add_argument("--consistency-laps", type=int, default=1,
                        help="laps of each consistency run (10: how far a calibrated lab robot's odometry drifts "
                             "over ten laps)")
    parser.add_argument("--secure-laps", type=int, default=1, help="laps of the secure-against-plain comparison")
    parser.add_argument("--secure", metavar="DIR", type=Path, default=None,
                        help="the secrets of its secure mesh (`wheelmesh secure init DIR`; default: new ones)")
    parser.add_argument("--fleets", default="1,2,4,8", help="robot counts of the fleet-cost runs (one lap each)")
    parser.add_argument("--ros2-laps", type=int, default=10,
                        help="laps of the ROS 2 bridge's loss count at real time x5 (needs the ros2 extra)")
    parser.add_argument("--soak-laps", type=int, default=40, help="laps of the soak's mission (open loop)")
    parser.add_argument("--only", action="append", choices=SECTIONS, default=None, metavar="SECTION",
                        help=f"run only this section, repeatable ({', '.join(SECTIONS)})")
    parser.add_argument("--output", type=Path, default=Path("bench.json"))


def plan_from(args: argparse.Namespace) -> Plan:
    """The flags as a plan, or a ConfigError naming the first that cannot give a figure."""
    try:
        laps = tuple(int(v) for v in args.laps.split(","))
        closed_laps = tuple(int(v) for v in args.closed_loop_laps.split(",") if v)
        fleets = tuple(int(v) for v in args.fleets.split(",") if v)
    except ValueError as exc:
        raise ConfigError(f"--laps, --closed-loop-laps and --fleets take comma-separated integers: {exc}") from exc
    if any(not 1 <= n <= MAX_ROBOTS["open"] for n in fleets):
        raise ConfigError(f"--fleets: between 1 and {MAX_ROBOTS['open']} robots")
    counts = [*laps, *closed_laps, args.secure_laps, args.consistency_runs, args.consistency_laps,
              args.placement_laps]
    if any(n < 1 for n in counts) or args.messages < 100 or args.pings < 10:
        raise ConfigError("laps must be positive, --messages >= 100, --pings >= 10")
    if args.calibration_seeds < 2:
        raise ConfigError("--calibration-seeds must be at least 2 (its figures are a spread)")
    if args.secure is not None and not (args.secure / "ca.pem").is_file():
        raise ConfigError(f"--secure {args.secure}: no secrets there (create them with `wheelmesh secure init`)")
    if args.ros2_laps < 1 or args.soak_laps < 1:
        raise ConfigError("--ros2-laps and --soak-laps must be positive")
    wanted = set(args.only or SECTIONS)
    return Plan(sections=tuple(s for s in SECTIONS if s in wanted), laps=laps, closed_loop_laps=closed_laps,
                placement_laps=args.placement_laps, placed=args.placement == "auto", messages=args.messages,
                pings=args.pings, calibration_seeds=args.calibration_seeds, consistency_runs=args.consistency_runs,
                consistency_laps=args.consistency_laps, secure_laps=args.secure_laps, secure=args.secure,
                fleets=fleets, ros2_laps=args.ros2_laps, soak_laps=args.soak_laps, output=args.output)


# -- the sections: each measures, prints, and sets its fields of the results -----------------


def _messaging(plan: Plan, results: BenchResults) -> None:
    results.messaging = messaging.measure(plan.messages, plan.pings)
    messaging.print_messaging(results.messaging)


def _overhead(plan: Plan, results: BenchResults) -> None:
    results.overhead = [overhead.mesh_against_bare(mode, n, plan.placed)
                        for mode, counts in ((OPEN_LOOP, plan.laps), (CLOSED_LOOP, plan.closed_loop_laps))
                        for n in counts]
    overhead.print_overhead(results.overhead)
    results.growth = overhead.growth([run for run in results.overhead if run.mode == OPEN_LOOP])
    overhead.print_growth(results.growth)


def _placement(plan: Plan, results: BenchResults) -> None:
    results.placement = overhead.placement_pairs(plan.placement_laps)
    overhead.print_placement(results.placement)


def _odometry(plan: Plan, results: BenchResults) -> None:
    results.odometry = odometry.measure(max(10, *plan.laps))
    odometry.print_odometry(results.odometry)


def _secure(plan: Plan, results: BenchResults) -> None:
    results.secure = secure.measure(plan.secure_laps, plan.secure, placement=plan.placed)
    secure.print_secure(results.secure)


def _calibration_noise(plan: Plan, results: BenchResults) -> None:
    results.calibration_noise = calibration_noise.measure(plan.calibration_seeds)
    calibration_noise.print_calibration_noise(results.calibration_noise)


def _consistency(plan: Plan, results: BenchResults, keep: Callable[[], None]) -> None:
    results.consistency = consistency.measure(plan.consistency_runs, plan.consistency_laps, placement=plan.placed)
    consistency.print_consistency(results.consistency)
    if results.calibration_noise is not None:  # again with the k calibrate measured, from the section before
        keep()
        spread = results.calibration_noise.spread
        results.consistency_calibrated = consistency.measure(
            plan.consistency_runs, plan.consistency_laps, k=(spread["k_left"].mean, spread["k_right"].mean),
            source="k measured by calibrate (mean over its seeds)", placement=plan.placed)
        consistency.print_consistency(results.consistency_calibrated)


def _fleet(plan: Plan, results: BenchResults) -> None:
    results.fleet = [fleet.measure(n, placement=plan.placed) for n in plan.fleets]
    fleet.print_fleet(results.fleet)


def _ros2(plan: Plan, results: BenchResults) -> None:
    results.ros2_skipped = ros2.unavailable_reason()
    if results.ros2_skipped is not None:
        print(f"\nROS 2 bridge\n  skipped: {results.ros2_skipped}; to include it: uv sync --inexact --extra ros2 "
              "--extra ros2-build (README, ROS 2)", flush=True)
        return
    results.ros2 = ros2.measure(plan.ros2_laps)
    ros2.print_ros2(results.ros2)


def _sim_tick(plan: Plan, results: BenchResults) -> None:
    results.sim_tick = sim_tick.measure()
    sim_tick.print_sim_tick(results.sim_tick)


def _hosts(plan: Plan, results: BenchResults) -> None:
    results.hosts = hosts.measure()
    hosts.print_hosts(results.hosts)


def _reads(plan: Plan, results: BenchResults) -> None:
    results.reads = reads.measure()
    reads.print_reads(results.reads)


def _soak(plan: Plan, results: BenchResults) -> None:
    results.soak = soak.measure(plan.soak_laps)
    soak.print_soak(results.soak)


def _census(plan: Plan, results: BenchResults) -> None:
    results.census = census.measure()
    census.print_census(results.census)


def run(args: argparse.Namespace) -> int:
    plan = plan_from(args)
    results = BenchResults(machine=machine())

    def keep() -> None:  # every section's figures written as it finishes: a late failure loses nothing
        plan.output.write_bytes(msgspec.json.format(msgspec.json.encode(results), indent=2) + b"\n")

    sections = {"messaging": _messaging, "overhead": _overhead, "placement": _placement, "odometry": _odometry,
                "secure": _secure, "calibration_noise": _calibration_noise,
                "consistency": lambda p, r: _consistency(p, r, keep), "fleet": _fleet, "ros2": _ros2,
                "sim_tick": _sim_tick, "hosts": _hosts, "reads": _reads, "soak": _soak,
                "census": _census}
    print(f"machine: {results.machine.cpu}, {results.machine.cores} cores", flush=True)
    for name in plan.sections:
        sections[name](plan, results)
        keep()
    print(f"\nwrote {plan.output}")
    return 0
