"""The simulator's side of lockstep, as a pure state machine (no I/O, no clock).

Participants join and leave (liveliness tokens, in the mesh) and acknowledge ticks by
their stamp. The simulator may step past the tick at `stamp` when every live participant
has acknowledged it and, if one said it commanded that tick, the command stamped with it
has arrived: Zenoh keeps order per key, not across keys, so the acknowledgement can
overtake the command it announces.
"""

from __future__ import annotations

COMMAND_DUE = "(the wheel command announced for this tick)"


class LockstepBarrier:
    def __init__(self) -> None:
        self.acked: dict[str, int] = {}  # live participant -> last acknowledged stamp
        self.awaited_command_ns = -1  # a participant said it commanded this tick

    @property
    def empty(self) -> bool:
        return not self.acked

    def join(self, name: str) -> bool:
        """True if `name` is new (it has acknowledged nothing yet)."""
        if name in self.acked:
            return False
        self.acked[name] = -1
        return True

    def leave(self, name: str) -> bool:
        """True if `name` was a participant."""
        return self.acked.pop(name, None) is not None

    def ack(self, name: str, stamp_ns: int, *, commanded: bool) -> None:
        """An acknowledgement from a participant; one from a stranger is ignored."""
        if name not in self.acked:
            return
        self.acked[name] = max(self.acked[name], stamp_ns)
        if commanded:
            self.awaited_command_ns = max(self.awaited_command_ns, stamp_ns)

    def waiting_for(self, stamp_ns: int, newest_command_ns: int) -> list[str]:
        """What the tick at `stamp_ns` still waits for (sorted names, or COMMAND_DUE);
        empty when the sim may step. An empty barrier waits for nobody: the caller
        decides whether to hold time still until someone joins."""
        late = sorted(name for name, acked in self.acked.items() if acked < stamp_ns)
        if late:
            return late
        if self.awaited_command_ns >= stamp_ns and newest_command_ns < stamp_ns:
            return [COMMAND_DUE]
        return []
