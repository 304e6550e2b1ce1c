"""How noisy a robot's wheel travel is, from runs with a true pose (calibrate's straight
runs, or a recording's laps): k_left and k_right of the odometry's covariance model
(shared/core/covariance.py: a wheel's measured travel differs from what it rolled by
noise of variance k |ds|, Chong and Kleeman's model).

Each run is a sequence of samples (encoder angles and the true pose, every tick). Over a
window of a run, a wheel's measured travel is its radius times its encoder increment; what
it truly rolled is summed tick by tick from the true pose increments (each tick an arc of
the axle's centre, plus or minus half the separation times the turn), so a window may hold
a turn and a straight. The variance grows with the distance the wheel rolled (forward and
back both count), the systematic part with its signed travel. Their difference has a systematic part, a fraction
of the travel (a radius slightly off: removed by a fit through the origin), and a random
part whose variance is k |ds| from the slip plus a constant from the encoders' rounding
(two whole-count readings per window, independent of its length). So the squared
residuals are fitted as a straight line in the window's travel (weighted by the variance
the line predicts, refitted): the slope is k, the intercept the rounding. Windows of
several lengths give the line its slope: short ones are all rounding, long ones all
slip; each window a little longer at random, so that the rounding at its ends does not
repeat with its length. Windows of one length within a run do not overlap; the standard error comes from
resampling whole runs (windows of different lengths share data), so it says how far
another set of runs would put k. The rounding limits it: 200 m of runs of a 4096-count
encoder with 1e-9 m^2/m of slip give k to about 20 % (tests/test_wheel_noise.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.core.kinematics import wrap_angle

# (left angle rad, right angle rad, x m, y m, theta rad) at one instant of a run
Sample = tuple[float, float, float, float, float]
WINDOW_SAMPLES = (15, 30, 60, 120, 240, 480, 960)  # window lengths, in samples (ticks)
JITTER_SAMPLES = 15  # each window up to this much longer, at random: see _windows
BOOTSTRAP_RESAMPLES = 400
REWEIGHTINGS = 3  # the first fit unweighted, then weighted by the one before


@dataclass(frozen=True)
class WheelNoiseFit:
    k_left: float  # m^2 per m (clipped at 0)
    k_right: float
    stderr_left: float  # from resampling the runs
    stderr_right: float
    rounding_left: float  # m^2: the residual variance of a window of no length
    rounding_right: float
    windows: int  # per wheel, over every length
    distance: float  # m driven, per wheel, over every run


def true_wheel_travel(before: Sample, after: Sample, separation: float) -> tuple[float, float]:
    """What the left and right wheels rolled between two samples, from the true poses:
    the signed arc of the axle's centre, minus and plus half the separation times the turn."""
    _, _, x0, y0, theta0 = before
    _, _, x1, y1, theta1 = after
    turn = wrap_angle(theta1 - theta0)
    mid = theta0 + turn / 2.0
    chord = (x1 - x0) * math.cos(mid) + (y1 - y0) * math.sin(mid)
    arc = chord if abs(turn) < 1e-9 else chord * (turn / 2.0) / math.sin(turn / 2.0)
    return arc - separation * turn / 2.0, arc + separation * turn / 2.0


def _per_tick_travel(run: list[Sample], separation: float) -> tuple[np.ndarray, np.ndarray]:
    """The run's true wheel travel from its start to each sample, (n, 2), signed, and the
    distance each wheel rolled to each sample, (n, 2): tick by tick, so that a window may
    hold turns and straights (a recording's arcs), not only one arc."""
    ticks = np.array([true_wheel_travel(before, after, separation)
                      for before, after in zip(run, run[1:], strict=False)], dtype=float).reshape(-1, 2)
    zero = np.zeros((1, 2))
    return np.vstack([zero, np.cumsum(ticks, axis=0)]), np.vstack([zero, np.cumsum(np.abs(ticks), axis=0)])


def _windows(run: list[Sample], true_travel: np.ndarray, distance: np.ndarray, radii: tuple[float, float],
             lengths: tuple[int, ...], rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(true travel, distance rolled, measured minus true) per window of `run` and wheel:
    arrays of shape (n, 2), from the run's `_per_tick_travel`. Each window is its nominal
    length plus up to JITTER_SAMPLES at random: at a steady speed the encoders' rounding at
    a window's two ends would otherwise repeat with the length (its variance a function of
    the length: a false slope)."""
    travel, rolled, error = [], [], []
    for n in lengths:
        start = 0
        while True:
            end = start + n + int(rng.integers(0, JITTER_SAMPLES + 1))
            if end >= len(run):
                break
            before, after = run[start], run[end]
            moved = true_travel[end] - true_travel[start]
            measured = (radii[0] * (after[0] - before[0]), radii[1] * (after[1] - before[1]))
            travel.append(moved)
            rolled.append(distance[end] - distance[start])
            error.append((measured[0] - moved[0], measured[1] - moved[1]))
            start = end
    shape = (-1, 2)
    return (np.asarray(travel, dtype=float).reshape(shape), np.asarray(rolled, dtype=float).reshape(shape),
            np.asarray(error, dtype=float).reshape(shape))


def _slope_and_intercept(travel: np.ndarray, rolled: np.ndarray, error: np.ndarray) -> tuple[float, float]:
    """One wheel: the systematic fraction of its travel removed, the squared residuals as
    k * (distance rolled) + q, by least squares weighted with the variance the line
    predicts (a squared residual's spread grows with its expectation: unweighted, the few
    long windows would decide)."""
    scale = float(np.dot(error, travel) / np.dot(travel, travel)) if np.any(travel) else 0.0
    squared = (error - scale * travel) ** 2
    design = np.column_stack([rolled, np.ones_like(rolled)])
    weights = np.ones_like(squared)
    for _ in range(REWEIGHTINGS):
        (slope, intercept), *_ = np.linalg.lstsq(design * weights[:, None], squared * weights, rcond=None)
        predicted = np.maximum(design @ np.array([max(slope, 0.0), max(intercept, 0.0)]), 1e-30)
        weights = 1.0 / predicted  # rows scaled by 1/variance: weights 1/variance^2 in the sum of squares
    return float(slope), float(intercept)


def fit_wheel_noise(runs: list[list[Sample]], radius_left: float, radius_right: float, separation: float, *,
                    lengths: tuple[int, ...] = WINDOW_SAMPLES, seed: int = 0) -> WheelNoiseFit:
    """k_left and k_right from `runs` (each at least two samples; a sample per control
    tick), with the geometry the odometry believes (its calibration: a radius off shows
    as the systematic part); `seed`: the windows' jitter and the resampling."""
    runs = [run for run in runs if len(run) >= 2]
    if len(runs) < 2:
        raise ValueError("the wheel noise needs at least two runs of two samples or more")
    radii = (radius_left, radius_right)
    rng = np.random.default_rng(seed)
    travels = [_per_tick_travel(run, separation) for run in runs]
    per_run = [_windows(run, true_travel, distance, radii, lengths, rng)
               for run, (true_travel, distance) in zip(runs, travels, strict=True)]

    def fit(indices) -> list[tuple[float, float]]:
        travel, rolled, error = (np.concatenate([per_run[i][part] for i in indices]) for part in range(3))
        return [_slope_and_intercept(travel[:, wheel], rolled[:, wheel], error[:, wheel]) for wheel in (0, 1)]

    (k_left, q_left), (k_right, q_right) = fit(range(len(runs)))
    resampled = np.array([[slope for slope, _ in fit(rng.integers(0, len(runs), len(runs)))]
                          for _ in range(BOOTSTRAP_RESAMPLES)])
    windows = sum(len(travel) for travel, _, _ in per_run)
    distance = float(sum(rolled[-1, 0] for _travel, rolled in travels))
    return WheelNoiseFit(k_left=max(k_left, 0.0), k_right=max(k_right, 0.0),
                         stderr_left=float(np.std(resampled[:, 0])), stderr_right=float(np.std(resampled[:, 1])),
                         rounding_left=q_left, rounding_right=q_right, windows=windows, distance=distance)
