"""The odometry covariance (shared/core/covariance.py) against closed forms and against
Monte Carlo runs of the exact-arc odometry with noisy wheel travel."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.core.covariance import PoseCovariance, pose_covariance_6x6, twist_covariance_6x6
from shared.core.kinematics import integrate_arc

K, B = 2e-6, 0.32  # m, m


def test_a_straight_run_grows_as_the_closed_form_says():
    step, steps = 0.0025, 4000  # 10 m in 2.5 mm steps
    covariance = PoseCovariance(K, K, B)
    for _ in range(steps):
        covariance.update(0.0, step, step, 1 / 60)
    length = step * steps
    xx, xy, xt, yy, yt, tt = covariance.pose
    assert tt == pytest.approx(2 * K * length / B**2, rel=1e-9)  # heading: a random walk in distance
    assert xx == pytest.approx(K * length / 2, rel=1e-9)  # along the path: the mean of two walks
    assert yy == pytest.approx(2 * K * length**3 / (3 * B**2), rel=1e-3)  # across it: the heading's integral
    assert yt == pytest.approx(K * length**2 / B**2, rel=1e-3)
    assert xy == pytest.approx(0.0, abs=1e-15) and xt == pytest.approx(0.0, abs=1e-15)
    vv, vw, ww = covariance.twist
    assert vv == pytest.approx(2 * K * step / (4 * (1 / 60) ** 2)) and vw == 0.0
    assert ww == pytest.approx(2 * K * step / (B**2 * (1 / 60) ** 2))


def test_the_propagated_covariance_matches_monte_carlo_runs_of_the_odometry():
    rng = np.random.default_rng(5)
    runs, steps = 4000, 300
    # A curve with a turn in place in the middle: both Jacobians matter.
    ds_left = np.concatenate([np.full(100, 0.0030), np.full(100, -0.0020), np.full(100, 0.0020)])
    ds_right = np.concatenate([np.full(100, 0.0030), np.full(100, 0.0020), np.full(100, 0.0025)])
    covariance = PoseCovariance(K, 3 * K, B)
    theta = 0.0
    x = y = 0.0
    for left, right in zip(ds_left, ds_right, strict=True):
        covariance.update(theta, left, right, 1 / 60)
        x, y, theta = integrate_arc(x, y, theta, (left + right) / 2, (right - left) / B)
    noisy_left = ds_left + rng.standard_normal((runs, steps)) * np.sqrt(K * np.abs(ds_left))
    noisy_right = ds_right + rng.standard_normal((runs, steps)) * np.sqrt(3 * K * np.abs(ds_right))
    ends = np.zeros((runs, 3))
    for i in range(steps):  # vectorised over the runs: the exact arc, step by step
        distance, dtheta = (noisy_left[:, i] + noisy_right[:, i]) / 2, (noisy_right[:, i] - noisy_left[:, i]) / B
        mid = ends[:, 2] + dtheta / 2
        chord = np.where(np.abs(dtheta) > 1e-12, 2 * distance / np.where(dtheta == 0, 1, dtheta)
                         * np.sin(dtheta / 2), distance)
        ends[:, 0] += chord * np.cos(mid)
        ends[:, 1] += chord * np.sin(mid)
        ends[:, 2] += dtheta
    empirical = np.cov(ends.T)
    predicted = np.asarray(covariance.matrix())
    assert np.mean(ends, axis=0) == pytest.approx([x, y, theta], abs=3 * math.sqrt(predicted.max() / runs) + 1e-9)
    for i in range(3):
        assert empirical[i, i] == pytest.approx(predicted[i, i], rel=0.1), (i, empirical, predicted)
    correlation = predicted[0, 1] / math.sqrt(predicted[0, 0] * predicted[1, 1])
    assert empirical[0, 1] / math.sqrt(empirical[0, 0] * empirical[1, 1]) == pytest.approx(correlation, abs=0.05)


def test_the_covariances_take_nav_msgs_layout():
    pose = pose_covariance_6x6([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    rows = [pose[i * 6:(i + 1) * 6] for i in range(6)]
    assert rows[0] == [1.0, 2.0, 0, 0, 0, 3.0] and rows[1] == [2.0, 4.0, 0, 0, 0, 5.0]
    assert rows[5] == [3.0, 5.0, 0, 0, 0, 6.0] and rows[2] == rows[3] == rows[4] == [0.0] * 6
    twist = twist_covariance_6x6((1.0, 2.0, 3.0))
    assert twist[0] == 1.0 and twist[5] == twist[30] == 2.0 and twist[35] == 3.0 and sum(twist) == 8.0
