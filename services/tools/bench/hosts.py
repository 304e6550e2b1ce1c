"""Laps across three emulated hosts against one-way delay and loss (services/tools/hosts_lap.py:
the sim on a; odometry, controller and mission on b; markers and recorders on c).

What latency costs the closed loop, against the protocol's own bound: a period's plan
needs the odometry of the period before's start, so the state of that tick goes to the
odometry, its pose to the controller and the next promise back, a round trip of 2d (d one
way) beside the sim's stepping. If every period waited out a whole round trip, a period
would last at most max(T, 2d + T) (T: the period without delay, which holds what the
round trip does on the way). `share` is how much of the added round trip the periods
actually pay: (period - T) / 2d. Open loop promises seconds ahead, so delay costs it next
to nothing. Needs root (network namespaces); without, one line says so.
"""

from __future__ import annotations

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


class Hosts(msgspec.Struct):
    runs: list[HostRun] = []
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
    return Hosts(runs=runs)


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
