"""Wheel rate limits (shared/core/limits.py), closed-form on round numbers."""

from __future__ import annotations

import math

import pytest

from shared.core.limits import WheelLimits


def test_rates_are_clamped_to_the_maximum_each_way():
    assert WheelLimits(max_rate=10.0).apply((0.0, 0.0), (25.0, -25.0), 0.1) == (10.0, -10.0)
    assert WheelLimits(max_rate=10.0).apply((0.0, 0.0), (3.0, -0.5), 0.1) == (3.0, -0.5)


def test_acceleration_is_limited_per_step_and_nan_turns_a_limit_off():
    limits = WheelLimits(max_rate=math.nan, max_acceleration=10.0)  # 1 rad/s per 0.1 s step
    assert limits.apply((0.0, 5.0), (3.0, 0.0), 0.1) == pytest.approx((1.0, 4.0))
    assert WheelLimits(max_rate=math.nan).apply((0.0, 0.0), (1e308, -1e308), 0.1) == (1e308, -1e308)


@pytest.mark.parametrize("limits", [WheelLimits(max_rate=0.0), WheelLimits(max_acceleration=-1.0)])
def test_a_limit_must_be_positive_or_off(limits):
    with pytest.raises(ValueError, match="must be positive or nan"):
        limits.validate()
