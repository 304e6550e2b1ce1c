"""How long the bridge, in lockstep, holds each tick for the ROS side (no I/O, no clock).

ROS nodes give no sign that they have handled a `/clock`: a timer-driven node publishes
only at some ticks and is silent at the rest. So after publishing a tick's rows the
bridge keeps the sim at that tick for an answer window: `quiet_s` of wall time for a
first answer, then `more_s` after each answer (a callback that publishes the left wheel,
then the right, then calls `/mark_position`: measured, the first comes 1.4-3 ms after
the `/clock`, the mark up to 14 ms), and never more than `bound_s` in all. Only the
first wait is paid at every tick. What comes in the window answered that tick and takes
effect from its stamp; what comes outside any window (a node slower than `quiet_s`, or
one on wall time) takes effect from the tick the sim is held at when it arrives, and is
counted late.

The run depends only on every answer coming in its own tick's window, not on how long
the windows are; so after a late answer the first wait grows (to `GROWTH` times how late
it came, up to the bound) on a machine that turned slow (a CPU burner beside it: some
answers took 10-30 ms). It grows on late answers only: grown with every slow one that
still came in time (to twice the slowest), a quiet unpaced lap took 139 s instead of 101.
"""

from __future__ import annotations

from dataclasses import dataclass

DEFAULT_QUIET_S = 0.010
DEFAULT_MORE_S = 0.05
DEFAULT_BOUND_S = 1.0
GROWTH = 2.0


@dataclass
class AnswerWindow:
    quiet_s: float = DEFAULT_QUIET_S
    more_s: float = DEFAULT_MORE_S
    bound_s: float = DEFAULT_BOUND_S
    stamp_ns: int | None = None  # the tick held for the ROS side, None when no window is open
    opened_at: float = 0.0
    closes_at: float = 0.0
    answered: int = 0  # commands and marks that came in a window
    late: int = 0  # those that came outside any window
    slowest_s: float = 0.0  # the longest a first answer took after its window opened

    def open(self, stamp_ns: int, now: float) -> None:
        """The rows of `stamp_ns` went to ROS at `now`: hold that tick for the answers."""
        self.stamp_ns, self.opened_at, self.closes_at = stamp_ns, now, now + self.quiet_s

    def answer(self, at: float) -> bool:
        """A command or mark reached the bridge at `at` (when ROS handed it over, not when
        the node's thread got to it): True if in the open window (it is that tick's, and
        the window waits `more_s` more, within the bound), else counted late."""
        if self.stamp_ns is None or at > self.closes_at:
            self.late += 1
            self._grow(at - self.opened_at)  # at least this late after the newest /clock
            return False
        if self.closes_at == self.opened_at + self.quiet_s:  # the tick's first answer
            self.slowest_s = max(self.slowest_s, at - self.opened_at)
        self.closes_at = min(max(self.closes_at, at + self.more_s), self.opened_at + self.bound_s)
        self.answered += 1
        return True

    def _grow(self, latency_s: float) -> None:
        """The first wait of the windows to come: room for an answer `GROWTH` times as slow."""
        self.quiet_s = min(self.bound_s, max(self.quiet_s, GROWTH * latency_s))

    def due(self, now: float) -> bool:
        """The open window has passed at `now` (what came before it should be looked at first)."""
        return self.stamp_ns is not None and now >= self.closes_at

    def close_due(self, now: float) -> int | None:
        """The stamp whose window has passed at `now` (it closes), else None."""
        if self.stamp_ns is None or now < self.closes_at:
            return None
        stamp, self.stamp_ns = self.stamp_ns, None
        return stamp

    def wait_s(self, now: float) -> float | None:
        """Wall seconds until the open window closes, None if none is open."""
        return None if self.stamp_ns is None else max(0.0, self.closes_at - now)
