"""Mesh overhead, cost growth and thread placement: N laps through the full mesh in
lockstep (every service of `wheelmesh demo`, both recorders included), open and closed
loop, against an in-process loop that steps the same world with the same controller (same
control period and latency) and the same odometry math for the same number of physics
steps (services/nodes/sim/bare_loop.py, a process of its own); the CPU each service used
per tick, from /proc, so the next bottleneck is visible."""

from __future__ import annotations

import msgspec
import numpy as np

from services.tools.bench.meshes import (
    CLOSED_LOOP_PERIOD,
    CONTROL_HZ,
    bare_loop_wall_s,
    mission_on_a_mesh,
    per_tick_us,
    ticks_of,
)
from shared.core.goal_executor import CLOSED_LOOP, OPEN_LOOP


class Closure(msgspec.Struct):
    true_distance_from_start_m: float
    odom_error_m: float


class OverheadRun(msgspec.Struct):
    mode: str
    laps: int
    control_hz: int
    placement: bool
    control_period_ticks: int | None
    sim_time_s: float
    ticks: int
    mesh_wall_s: float
    bare_wall_s: float
    ratio: float
    cpu_us_per_tick: dict[str, float]
    closure: Closure


class FailedRun(msgspec.Struct):
    """A run that did not finish, and why (the section's other runs still count)."""
    mode: str
    laps: int
    placement: bool
    error: str


class LinearFit(msgspec.Struct):
    slope: float
    intercept: float
    r2: float


class Growth(msgspec.Struct):
    wall_s_per_lap: LinearFit


def mesh_against_bare(mode: str, laps: int, placement: bool) -> OverheadRun:
    """The laps on a mesh (placed as `up --placement auto` places it, or not), then the
    bare loop of the same ticks, one after the other."""
    summary, cpu, _ = mission_on_a_mesh(laps, mode, placement=placement)
    ticks = ticks_of(summary)
    bare_s = bare_loop_wall_s("overhead", f"--laps={laps}", f"--control-hz={CONTROL_HZ}", f"--ticks={ticks}",
                              f"--mode={mode}", f"--control-period={CLOSED_LOOP_PERIOD}")
    run = OverheadRun(mode=mode, laps=laps, control_hz=CONTROL_HZ, placement=placement,
                      control_period_ticks=CLOSED_LOOP_PERIOD if mode == CLOSED_LOOP else None,
                      sim_time_s=summary.sim_time_s, ticks=ticks, mesh_wall_s=summary.wall_time_s,
                      bare_wall_s=bare_s, ratio=summary.wall_time_s / bare_s, cpu_us_per_tick=per_tick_us(cpu, ticks),
                      closure=Closure(true_distance_from_start_m=summary.closure.true_distance_from_start_m,
                                      odom_error_m=summary.closure.odom_error_m))
    print(f"  {mode} {laps} lap(s){' placed' if placement else ''}: mesh {run.mesh_wall_s:.1f} s, "
          f"bare {bare_s:.1f} s", flush=True)
    return run


def mesh_against_bare_or_failure(mode: str, laps: int, placement: bool) -> OverheadRun | FailedRun:
    try:
        return mesh_against_bare(mode, laps, placement)
    except (RuntimeError, TimeoutError) as exc:  # RequestError and ServiceDied are RuntimeErrors
        print(f"  {mode} {laps} lap(s){' placed' if placement else ''}: failed: {exc}", flush=True)
        return FailedRun(mode=mode, laps=laps, placement=placement, error=str(exc))


def growth(runs: list[OverheadRun]) -> Growth:
    """Mesh wall time against the number of laps: the slope of a linear fit."""
    xs, ys = [r.laps for r in runs], [r.mesh_wall_s for r in runs]
    if len(set(xs)) < 2:
        return Growth(LinearFit(slope=float("nan"), intercept=float("nan"), r2=float("nan")))
    slope, intercept = np.polyfit(xs, ys, 1)
    predicted = np.polyval([slope, intercept], xs)
    ss_res = float(np.sum((np.asarray(ys) - predicted) ** 2))
    ss_tot = float(np.sum((np.asarray(ys) - np.mean(ys)) ** 2)) or 1.0
    return Growth(LinearFit(slope=float(slope), intercept=float(intercept), r2=1.0 - ss_res / ss_tot))


def placement_pairs(laps: int) -> list[OverheadRun | FailedRun]:
    """Each mode unplaced and placed, one after the other."""
    return [mesh_against_bare_or_failure(mode, laps, placed) for mode in (OPEN_LOOP, CLOSED_LOOP)
            for placed in (False, True)]


def print_overhead(runs: list[OverheadRun]) -> None:
    print("\nmesh (lockstep, every service) against the bare in-process loop; CPU per tick per service")
    print(f"{'mode':<12}{'laps':>5}{'sim s':>9}{'mesh s':>9}{'bare s':>9}{'ratio':>7}   cpu us/tick")
    for run in runs:
        cpu = ", ".join(f"{name} {us:.0f}" for name, us in sorted(run.cpu_us_per_tick.items()))
        print(f"{run.mode:<12}{run.laps:>5}{run.sim_time_s:>9.1f}{run.mesh_wall_s:>9.1f}"
              f"{run.bare_wall_s:>9.2f}{run.ratio:>7.2f}   {cpu}")


def print_growth(g: Growth) -> None:
    fit = g.wall_s_per_lap
    print(f"\ncost growth (open loop): {fit.slope:.2f} s of wall time per lap (R^2 {fit.r2:.4f})")


def print_placement(runs: list[OverheadRun | FailedRun]) -> None:
    print("\nplacement (the sim's stepping thread alone on a core, the rest on the others), side by side:")
    for mode in (OPEN_LOOP, CLOSED_LOOP):
        unplaced, placed = (next(r for r in runs if r.mode == mode and r.placement is p) for p in (False, True))
        failed = next((r for r in (unplaced, placed) if isinstance(r, FailedRun)), None)
        if failed is not None:
            print(f"  {mode:<11} not compared: {failed.error}")
            continue
        print(f"  {mode:<11} {placed.laps} laps: unplaced {unplaced.mesh_wall_s:.1f} s ({unplaced.ratio:.2f}x "
              f"the bare loop), placed {placed.mesh_wall_s:.1f} s ({placed.ratio:.2f}x); placed/unplaced "
              f"{placed.mesh_wall_s / unplaced.mesh_wall_s:.2f}")
