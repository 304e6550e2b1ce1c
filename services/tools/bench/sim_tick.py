"""The simulator's own Python per tick beside PyBullet's step, in a process of its own
(services/nodes/sim/tick_cost.py): what a leaner tick would save on the mesh's critical
path, measured without the mesh's noise around it. Ideal and noisy robots; each run's
digest of the rows it published (the same digest: the same bits)."""

from __future__ import annotations

import statistics
import subprocess
import sys

import msgspec

from services.tools.supervision import REPO

RUNS = 3


class TickCost(msgspec.Struct):
    noisy: bool
    ticks: int
    tick_us: float
    physics_us: float
    digest: str

    @property
    def overhead(self) -> float:
        """The sim's own Python per tick over PyBullet's time per tick."""
        return (self.tick_us - self.physics_us) / self.physics_us


class SimTick(msgspec.Struct):
    runs: list[TickCost]
    median_overhead: float  # over every run, ideal and noisy


def measure(ticks: int = 3000) -> SimTick:
    runs = []
    for _ in range(RUNS):
        for noisy in (False, True):
            out = subprocess.run([sys.executable, "-m", "services.nodes.sim.tick_cost", f"--ticks={ticks}",
                                  *(["--noisy"] if noisy else [])], cwd=REPO, capture_output=True, check=True,
                                 stdin=subprocess.DEVNULL).stdout
            runs.append(msgspec.convert({**msgspec.json.decode(out), "noisy": noisy}, TickCost))
    return SimTick(runs=runs, median_overhead=statistics.median(run.overhead for run in runs))


def print_sim_tick(s: SimTick) -> None:
    print("\nthe sim's tick in one process (lockstep, promised a period at a time; no peers)")
    print(f"{'robot':<7}{'ticks':>7}{'tick us':>9}{'physics us':>12}{'own us':>8}{'own/physics':>13}  digest")
    for r in s.runs:
        print(f"{'noisy' if r.noisy else 'ideal':<7}{r.ticks:>7}{r.tick_us:>9.1f}{r.physics_us:>12.1f}"
              f"{r.tick_us - r.physics_us:>8.1f}{r.overhead:>13.2f}  {r.digest}")
    print(f"  the sim's own Python per tick: {s.median_overhead:.2f} of PyBullet's time (median)")
