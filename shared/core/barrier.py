"""The simulator's side of lockstep, as pure state machines (no I/O, no clock).

Lookahead (conservative parallel simulation, Chandy-Misra-Bryant): each participant
promises how far ahead it is covered, "nothing more from me for the ticks stamped before
`until_ns`", and the simulator steps every tick stamped below the smallest live promise,
waiting only there. A participant that has promised nothing yet holds time at the tick
it joined. A commanding participant sends its wheel rates for the promised ticks with
the promise itself (stamped segments), so the sim looks commands up by stamp and no
promise can arrive without its commands.
"""

from __future__ import annotations

import bisect


class LockstepBarrier:
    def __init__(self) -> None:
        self.until: dict[str, int] = {}  # live participant -> the stamp its promise reaches

    @property
    def empty(self) -> bool:
        return not self.until

    def join(self, name: str) -> bool:
        """True if `name` is new (it has promised nothing yet)."""
        if name in self.until:
            return False
        self.until[name] = -1
        return True

    def leave(self, name: str) -> bool:
        """True if `name` was a participant."""
        return self.until.pop(name, None) is not None

    def promise(self, name: str, until_ns: int) -> None:
        """A promise from a participant (one from a stranger is ignored); a promise never
        moves back, so one overtaken on the wire changes nothing."""
        if name in self.until:
            self.until[name] = max(self.until[name], until_ns)

    def waiting_for(self, stamp_ns: int) -> list[str]:
        """Who has not promised the tick at `stamp_ns` (sorted); empty when the sim may
        step it. An empty barrier waits for nobody: the caller decides whether to hold
        time still until someone joins."""
        return sorted(name for name, until in self.until.items() if until <= stamp_ns)

    def reach(self) -> int | None:
        """The smallest live promise: the sim may step every tick stamped below it."""
        return min(self.until.values()) if self.until else None


class CommandSchedule:
    """Wheel rates by sim stamp, from the segments participants promised: the rates of a
    tick are those of the last segment starting at or before it, up to the end of the
    promise that carried them (beyond it nothing was said)."""

    def __init__(self) -> None:
        self._starts: list[int] = []
        self._rates: list[tuple[float, float]] = []
        self._until = -1  # the end of the newest plan

    def __len__(self) -> int:
        return len(self._starts)

    def add(self, segments: list[tuple[int, float, float]], until_ns: int) -> None:
        """(start_ns, left, right) in time order, promised up to `until_ns`. A later plan
        replaces what an earlier one said from its first start on."""
        if not segments:
            return
        cut = bisect.bisect_left(self._starts, segments[0][0])
        del self._starts[cut:], self._rates[cut:]
        for start, left, right in segments:
            self._starts.append(start)
            self._rates.append((left, right))
        self._until = until_ns

    def at(self, stamp_ns: int) -> tuple[float, float] | None:
        """The rates for the tick at `stamp_ns`, or None if no plan covers it."""
        index = bisect.bisect_right(self._starts, stamp_ns) - 1
        return self._rates[index] if index >= 0 and stamp_ns < self._until else None

    def forget_before(self, stamp_ns: int) -> None:
        """Drop the segments that no tick from `stamp_ns` on can use (keep the one in force)."""
        index = bisect.bisect_right(self._starts, stamp_ns) - 1
        if index > 0:
            del self._starts[:index], self._rates[:index]

    def clear(self) -> None:
        self._starts.clear()
        self._rates.clear()
        self._until = -1
