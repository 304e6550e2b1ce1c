"""Laps across three emulated hosts against one-way delay and loss (services/tools/hosts_lap.py:
the sim on a; odometry, controller and mission on b; markers and recorders on c).

What latency costs the closed loop, against the protocol's own bound: a period's plan
needs the odometry of the period before's start, so the state of that tick goes to the
odometry, its pose to the controller and the next promise back, a round trip of 2d (d one
way) beside the sim's stepping. If every period waited out a whole round trip, a period
would last at most max(T, 2d + T) (T: the period without delay, which holds what the
round trip does on the way). `share` is how much of the added round trip the periods
actually pay: (period - T) / 2d. Open loop promises seconds ahead, so delay costs it next
to nothing. Then the three topologies side by side, alternating (peers, the default;
every service a client of the sim's router; a router per host, each host's share started
with `up --only --router`), a closed-loop lap each at 1 ms each way. Needs root (network
namespaces); without, one line says so.
"""

from __future__ import annotations

import statistics
import tempfile
from pathlib import Path

import msgspec

from services.tools.emulated_hosts import EmulatedHosts, unavailable_reason
from services.tools.hosts_lap import HOSTS, final_poses, lap_across_hosts
from shared.core.goal_executor import CLOSED_LOOP, OPEN_LOOP

# (mode, one-way delay ms, loss): every delay at no loss, every loss at 5 ms, closed loop;
# open loop at the extremes.
SETTINGS = [(CLOSED_LOOP, d, 0.0) for d in (0, 1, 5, 20)] + [(CLOSED_LOOP, 5, loss) for loss in (0.01, 0.05)] + [
    (OPEN_LOOP, 0, 0.0), (OPEN_LOOP, 20, 0.0), (OPEN_LOOP, 5, 0.05)]
# Wall time is given per 0.1 s of sim time: one closed-loop period at the controller's
# default (6 ticks of 60 Hz; `wheelmesh controller --help`).
PERIOD_S = 0.1
TOPOLOGIES = {"peers": {}, "clients of the hub": {"client": True}, "a router per host": {"by_up": True, "router": True}}
TOPOLOGY_DELAY_MS = 1.0
TOPOLOGY_ROUNDS = 3


class HostRun(msgspec.Struct):
    mode: str
    delay_ms: float
    loss: float
    laps: int
    completed: bool
    wall_s: float  # the mission's timed part (summary.json), or the whole run if it failed
    period_ms: float  # wall ms per control period of sim time
    bound_ms: float | None = None  # closed loop: max(T, 2d + T), every period waiting out its round trip
    share: float | None = None  # closed loop with delay: (period - T) / 2d
    same_poses: bool | None = None  # the final poses those of the mode's run without delay, to the bit


class TopologyRuns(msgspec.Struct):
    topology: str
    wall_s: list[float]  # one closed-loop lap each round; a failed one is not counted
    same_poses: bool  # every completed lap's final poses those of the first peers' lap


class Hosts(msgspec.Struct):
    runs: list[HostRun] = []
    topologies: list[TopologyRuns] = []
    skipped: str | None = None


def measure(laps: int = 1) -> Hosts:
    reason = unavailable_reason()
    if reason is not None:
        return Hosts(skipped=reason)
    runs: list[HostRun] = []
    reference: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="wheelmesh-hosts-") as workdir, \
            EmulatedHosts(HOSTS, Path(workdir) / "hosts") as hosts:
        for index, (mode, delay_ms, loss) in enumerate(SETTINGS):
            hosts.set_link(delay_ms=delay_ms, loss=loss)
            lap = lap_across_hosts(hosts, Path(workdir) / f"run{index}", mode=mode, laps=laps, timeout=600)
            completed = lap.status == 0
            summary = lap.summary if completed else {}
            poses = final_poses(summary) if completed else None
            reference.setdefault(mode, poses) if delay_ms == 0 and loss == 0 else None
            wall_s = summary.get("wall_time_s", lap.wall_s)
            periods = summary.get("sim_time_s", 0.0) / PERIOD_S
            run = HostRun(mode=mode, delay_ms=delay_ms, loss=loss, laps=laps, completed=completed, wall_s=wall_s,
                          period_ms=1000 * wall_s / periods if periods else 0.0,
                          same_poses=None if poses is None or mode not in reference else poses == reference[mode])
            if mode == CLOSED_LOOP:
                base = next((r.period_ms for r in runs if r.mode == CLOSED_LOOP and r.delay_ms == 0), run.period_ms)
                run.bound_ms = max(base, 2 * delay_ms + base)
                run.share = (run.period_ms - base) / (2 * delay_ms) if delay_ms else None
            runs.append(run)
        topologies = _compare_topologies(hosts, Path(workdir))
    return Hosts(runs=runs, topologies=topologies)


def _compare_topologies(hosts: EmulatedHosts, workdir: Path) -> list[TopologyRuns]:
    hosts.set_link(delay_ms=TOPOLOGY_DELAY_MS)
    walls: dict[str, list[float]] = {name: [] for name in TOPOLOGIES}
    poses: dict[str, list[dict]] = {name: [] for name in TOPOLOGIES}
    for round_ in range(TOPOLOGY_ROUNDS):  # alternating: a slow spell of the machine spreads over all
        for name, how in TOPOLOGIES.items():
            lap = lap_across_hosts(hosts, workdir / f"{name.replace(' ', '-')}-{round_}", timeout=600, **how)
            if lap.status == 0:
                walls[name].append(lap.summary["wall_time_s"])
                poses[name].append(final_poses(lap.summary))
    reference = next(iter(poses["peers"]), None)
    return [TopologyRuns(topology=name, wall_s=walls[name],
                         same_poses=reference is not None and all(p == reference for p in poses[name]))
            for name in TOPOLOGIES]


def print_hosts(h: Hosts) -> None:
    print("\nacross three emulated hosts (sim on a; odometry, controller, mission on b; markers, recorders on c)")
    if h.skipped:
        print(f"  skipped: {h.skipped} (run the bench as root on Linux to include it)")
        return
    print(f"{'mode':<12}{'delay ms':>9}{'loss %':>8}{'lap s':>8}{'ms/0.1 s':>10}{'bound':>8}{'share':>7}  poses")
    for r in h.runs:
        bound = f"{r.bound_ms:.1f}" if r.bound_ms is not None else "-"
        share = f"{r.share:.2f}" if r.share is not None else "-"
        poses = "failed" if not r.completed else {True: "same", False: "differ", None: "-"}[r.same_poses]
        print(f"{r.mode:<12}{r.delay_ms:>9g}{100 * r.loss:>8g}{r.wall_s / r.laps:>8.1f}{r.period_ms:>10.2f}"
              f"{bound:>8}{share:>7}  {poses}")
    print("  ms/0.1 s: wall ms per closed-loop period of sim time; bound: max(T, 2d + T); share: (period - T) / 2d")
    print(f"\ntopologies, a closed-loop lap at {TOPOLOGY_DELAY_MS:g} ms each way, {TOPOLOGY_ROUNDS} alternating rounds")
    for t in h.topologies:
        laps = ", ".join(f"{wall:.1f}" for wall in t.wall_s) or "none completed"
        median = f"{statistics.median(t.wall_s):.1f} s" if t.wall_s else "-"
        print(f"  {t.topology:<20} median {median:>7} ({laps}); poses {'same' if t.same_poses else 'differ'}")
