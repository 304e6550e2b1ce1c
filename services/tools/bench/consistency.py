"""Odometry consistency: does the odometry know its own uncertainty? Seeded laps of a
robot with a preset's noise (`lab` by default); at the mission's end the error
e = odometry - truth against the propagated covariance P: NEES = e^T P^-1 e, whose mean
over the runs lies in the 95 % chi-square band if the covariance is consistent
(Bar-Shalom, Li & Kirubarajan, 5.4)."""

from __future__ import annotations

import math
import shutil
import statistics
import tempfile
from pathlib import Path

import msgspec
import numpy as np

from services.tools.bench.meshes import mission_on_a_mesh
from services.tools.supervision import ServiceMesh
from shared.contract.course import LAP_LENGTH
from shared.contract.messages import OdometryBatch
from shared.contract.realism import PRESETS as PRESETS_REALISM
from shared.contract.summary import MissionSummary
from shared.mesh.batch_history import fetch_history


class Consistency(msgspec.Struct):
    runs: int
    laps: int
    preset: str
    k: tuple[float, float]  # k_left, k_right the odometry was told
    k_source: str
    nees: list[float]
    nees_position: list[float]
    end_error_m: list[float]
    mean_end_error_m: float
    max_end_error_m: float
    mean_end_error_percent_of_path: float
    mean_nees: float
    band_3dof: tuple[float, float]
    mean_nees_position: float
    band_2dof: tuple[float, float]


def chi2_mean_band(dof: int, runs: int, z: float = 1.959964) -> tuple[float, float]:
    """The 95 % band of the mean of `runs` chi-square(`dof`) values: chi-square(dof * runs)
    / runs, its quantiles by Wilson and Hilferty's cube-root approximation."""
    k = dof * runs

    def quantile(sign: float) -> float:
        return k * (1 - 2 / (9 * k) + sign * z * math.sqrt(2 / (9 * k))) ** 3 / runs

    return quantile(-1.0), quantile(1.0)


def measure(runs: int, laps: int = 1, preset: str = "lab", k: tuple[float, float] | None = None,
            source: str = "", *, placement: bool = False) -> Consistency:
    """`runs` seeded `laps`-lap missions, the odometry told k_left, k_right: `k` (e.g. what
    `calibrate` measured), else the preset's slip."""
    k_left, k_right = k or PRESETS_REALISM[preset].slips
    source = source or f"{preset} preset slip"
    params = Path(tempfile.mkdtemp(prefix="wheelmesh-bench-params-")) / "params.toml"
    params.write_text(f"k_left = {k_left!r}\nk_right = {k_right!r}\nmethod = \"{source}\"\n")

    def covariance_at_end(mesh: ServiceMesh, summary: MissionSummary) -> list[float]:
        end = summary.final.stamp_ns
        rows = fetch_history(mesh.bus, mesh.keys.odom_history, OdometryBatch, end - 1, end + 1)
        return list(rows[0].pose_covariance[0])

    full, position, drift = [], [], []
    try:
        for seed in range(runs):
            summary, _, entries = mission_on_a_mesh(laps, record=False, params=str(params), placement=placement,
                                                    sim_args=(f"--realism={preset}", f"--noise-seed={seed}"),
                                                    then=covariance_at_end)
            odom, true = summary.final.odom, summary.final.true
            error = np.array([odom.x - true.x, odom.y - true.y, math.remainder(odom.theta - true.theta, 2 * math.pi)])
            xx, xy, xt, yy, yt, tt = entries
            covariance = np.array([[xx, xy, xt], [xy, yy, yt], [xt, yt, tt]])
            drift.append(math.hypot(error[0], error[1]))
            full.append(float(error @ np.linalg.solve(covariance, error)))
            position.append(float(error[:2] @ np.linalg.solve(covariance[:2, :2], error[:2])))
            print(f"  seed {seed}: error ({error[0] * 1000:+.2f}, {error[1] * 1000:+.2f}) mm, "
                  f"{math.degrees(error[2]):+.3f} deg; NEES {full[-1]:.2f}", flush=True)
    finally:
        shutil.rmtree(params.parent, ignore_errors=True)
    return Consistency(runs=runs, laps=laps, preset=preset, k=(k_left, k_right), k_source=source, nees=full,
                       nees_position=position, end_error_m=drift, mean_end_error_m=statistics.fmean(drift),
                       max_end_error_m=max(drift),
                       mean_end_error_percent_of_path=100 * statistics.fmean(drift) / (laps * LAP_LENGTH),
                       mean_nees=statistics.fmean(full), band_3dof=chi2_mean_band(3, runs),
                       mean_nees_position=statistics.fmean(position), band_2dof=chi2_mean_band(2, runs))


def print_consistency(c: Consistency) -> None:
    low, high = c.band_3dof
    plow, phigh = c.band_2dof
    print(f"\nodometry consistency over {c.runs} seeded {c.laps}-lap runs ({c.preset} preset; k_L "
          f"{c.k[0]:.2e}, k_R {c.k[1]:.2e}: {c.k_source}): mean NEES "
          f"{c.mean_nees:.2f} (95 % band {low:.2f}-{high:.2f}, 3 dof: x, y, theta); position only "
          f"{c.mean_nees_position:.2f} ({plow:.2f}-{phigh:.2f})")
    print(f"  odometry from the truth at the end: mean {c.mean_end_error_m * 1000:.1f} mm "
          f"({c.mean_end_error_percent_of_path:.3f} % of the path), worst {c.max_end_error_m * 1000:.1f} mm")
