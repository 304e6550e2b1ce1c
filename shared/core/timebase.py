"""Sim time from integer step counts, so it never accumulates rounding error."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Timebase:
    physics_hz: float = 240.0  # physics steps per sim second
    control_hz: float = 60.0  # control ticks per sim second; divides physics_hz

    @property
    def steps_per_tick(self) -> int:
        return round(self.physics_hz / self.control_hz)

    def stamp_ns(self, steps: int) -> int:
        """Sim time after `steps` physics steps, integer ns."""
        return steps * 1_000_000_000 // round(self.physics_hz)

    def tick_stamp_ns(self, tick: int) -> int:
        """Sim time of control tick `tick` (tick 0 at sim time 0)."""
        return self.stamp_ns(tick * self.steps_per_tick)
