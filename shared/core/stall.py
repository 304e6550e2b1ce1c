"""Noticing a goal that makes no progress (a robot pushing against a box, wheels that
slip), so that it is aborted with a reason instead of running for ever."""

from __future__ import annotations

DEFAULT_STALL_TIMEOUT_S = 5.0  # sim s without progress before a goal is aborted
MIN_PROGRESS = 0.005  # m (or m of wheel travel for a turn): what counts as getting closer


class StallWatch:
    """`update(stamp, goal, remaining)` is True once the goal's `remaining` (how far it
    still has to go) has not shrunk by MIN_PROGRESS for `timeout_ns` of sim time."""

    def __init__(self, timeout_ns: int):
        self.timeout_ns = timeout_ns
        self.goal: int | None = None
        self.best = 0.0
        self.since_ns = 0

    def update(self, stamp_ns: int, goal: int, remaining: float) -> bool:
        if goal != self.goal or remaining < self.best - MIN_PROGRESS:
            self.goal, self.best, self.since_ns = goal, remaining, stamp_ns
            return False
        return stamp_ns - self.since_ns > self.timeout_ns

    @property
    def stalled_s(self) -> float:
        return self.timeout_ns * 1e-9
