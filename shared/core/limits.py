"""Wheel rate limits, as diff_drive_controller's velocity and acceleration limits: pure
math, applied by the sim to every command before it reaches the physics. NaN means "no
limit"."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class WheelLimits:
    max_rate: float = 20.0  # rad/s per wheel (1 m/s on the nominal wheel; the seed drives at 3)
    max_acceleration: float = math.nan  # rad/s^2 per wheel; NaN: no limit

    def validate(self) -> None:
        for name, value in (("max wheel rate", self.max_rate), ("max wheel acceleration", self.max_acceleration)):
            if not (math.isnan(value) or value > 0):
                raise ValueError(f"{name} must be positive or nan (no limit), got {value}")

    def apply(self, previous: tuple[float, float], requested: tuple[float, float], dt: float) -> tuple[float, float]:
        """The rates to apply over a step of `dt` s after `previous`, given finite `requested` ones."""
        return self._one(previous[0], requested[0], dt), self._one(previous[1], requested[1], dt)

    def _one(self, before: float, wanted: float, dt: float) -> float:
        if not math.isnan(self.max_rate):
            wanted = max(-self.max_rate, min(self.max_rate, wanted))
        if not math.isnan(self.max_acceleration):
            step = self.max_acceleration * dt
            wanted = max(before - step, min(before + step, wanted))
        return wanted
