"""Calibration with noise: `wheelmesh calibrate` (shortened: 3 runs, 8 segments, one
square each way) on the README's asymmetric robot with a preset's noise, once per seed:
how far least squares lands from the truth, how much its estimates spread, and UMBmark's
E_max,syst before and after its corrections (read from the `[figures]` of the
calibration.toml it writes)."""

from __future__ import annotations

import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import msgspec

from services.tools.supervision import REPO
from shared.contract.realism import PRESETS as PRESETS_REALISM

# The README's asymmetric robot (its "Calibration" section), as `wheelmesh sim --true-*` flags.
ASYMMETRIC_ROBOT = {"radius-left": 0.0505, "radius-right": 0.0495, "separation": 0.33}
ESTIMATES = ("radius_left", "radius_right", "separation", "k_left", "k_right")


class SeededCalibration(msgspec.Struct):
    seed: int
    radius_left: float
    radius_right: float
    separation: float
    k_left: float
    k_right: float
    umbmark_before_m: float
    umbmark_after_one_pass_m: float
    umbmark_after_m: float
    umbmark_passes: int


class Spread(msgspec.Struct):
    mean: float
    stdev: float
    worst_error_pct: float


class CalibrationNoise(msgspec.Struct):
    seeds: int
    preset: str
    truth: dict[str, float]
    runs: list[SeededCalibration]
    spread: dict[str, Spread]


def calibrate_once(seed: int, preset: str) -> SeededCalibration:
    with tempfile.TemporaryDirectory(prefix="wheelmesh-bench-calibration-") as directory:
        output = Path(directory) / "calibration.toml"
        truth = [f"--sim-arg=--true-{name}={value}" for name, value in ASYMMETRIC_ROBOT.items()]
        result = subprocess.run(
            [sys.executable, "-m", "services.cli", "calibrate", "--runs", "3", "--segments", "8",
             "--umbmark-runs", "1", "--output", str(output), "--log-dir", directory,
             f"--sim-arg=--realism={preset}", f"--sim-arg=--noise-seed={seed}", *truth],
            capture_output=True, text=True, timeout=900, cwd=REPO)
        if result.returncode != 0:
            raise RuntimeError(f"wheelmesh calibrate (seed {seed}): {result.stderr.strip()[-500:]}")
        params = msgspec.toml.decode(output.read_bytes())
    figures = params["figures"]
    return SeededCalibration(
        seed=seed, radius_left=params["radius_left"], radius_right=params["radius_right"],
        separation=params["separation"], k_left=params.get("k_left", 0.0), k_right=params.get("k_right", 0.0),
        umbmark_before_m=figures["umbmark_e_max_syst_before_m"],
        umbmark_after_one_pass_m=figures["umbmark_e_max_syst_after_one_pass_m"],
        umbmark_after_m=figures["umbmark_e_max_syst_after_m"], umbmark_passes=int(figures["umbmark_passes"]))


def measure(seeds: int, preset: str = "lab") -> CalibrationNoise:
    runs = []
    for seed in range(seeds):
        r = calibrate_once(seed, preset)
        runs.append(r)
        print(f"  seed {seed}: r_L {r.radius_left:.5f}, r_R {r.radius_right:.5f}, b {r.separation:.5f}; "
              f"k_L {r.k_left:.2e}, k_R {r.k_right:.2e}; UMBmark {r.umbmark_before_m:.3f} -> "
              f"{r.umbmark_after_one_pass_m:.3f} m (one pass) -> {r.umbmark_after_m:.3f} m "
              f"({r.umbmark_passes} passes)", flush=True)
    k_left, k_right = PRESETS_REALISM[preset].slips
    truth = {"radius_left": ASYMMETRIC_ROBOT["radius-left"], "radius_right": ASYMMETRIC_ROBOT["radius-right"],
             "separation": ASYMMETRIC_ROBOT["separation"], "k_left": k_left, "k_right": k_right}
    spread = {}
    for name in ESTIMATES:
        values = [getattr(r, name) for r in runs]
        spread[name] = Spread(mean=statistics.fmean(values), stdev=statistics.stdev(values),
                              worst_error_pct=max(abs(v / truth[name] - 1) * 100 for v in values))
    return CalibrationNoise(seeds=seeds, preset=preset, truth=truth, runs=runs, spread=spread)


def print_calibration_noise(c: CalibrationNoise) -> None:
    print(f"\nleast squares with noise ({c.preset} preset, {c.seeds} seeds, shortened calibrate):")
    for name, s in c.spread.items():
        print(f"  {name:<13} truth {c.truth[name]:.5g}  mean {s.mean:.5g}  stdev {s.stdev:.1e}  "
              f"worst {s.worst_error_pct:.3f} %")
    before, one, last = (statistics.fmean(getattr(r, name) for r in c.runs)
                         for name in ("umbmark_before_m", "umbmark_after_one_pass_m", "umbmark_after_m"))
    print(f"  UMBmark E_max,syst: {before:.3f} m before, {one:.3f} m after one pass ({before / one:.1f}x), "
          f"{last:.3f} m after up to {max(r.umbmark_passes for r in c.runs)} passes ({before / last:.1f}x)")
