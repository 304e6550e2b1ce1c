"""The participant side of lockstep stepping.

A participant declares a liveliness token `wheelmesh/<robot>/lockstep/participants/<name>`
and, after it has done (and published) everything it does for a sim tick, acknowledges
that tick's stamp on `wheelmesh/<robot>/lockstep/ack/<name>`. Zenoh delivers in order per
key but not across keys, so nothing here relies on one message overtaking another:
everything carries the stamp of the tick it belongs to. A simulator in lockstep
advances only when every live participant has acknowledged the current tick; one that
closes its session drops out of the barrier on its own. Outside lockstep the
acknowledgements are simply not read.
"""

from __future__ import annotations

import queue
import time

import msgspec

from shared.bus import Bus
from shared.keys import Keys
from shared.messages import Clock, TickAck
from shared.zenoh_session import wait_for_links_to_settle


class LockstepHold:
    """`with LockstepHold(bus, keys, "mission") as stamp_ns:` keeps a lockstep sim at one
    tick (it joins and never answers) while the body sets things up, then leaves.

    Requests made inside (resets, goals) all land in the same tick, so a run that starts
    this way does not depend on how fast its requests travelled. Outside lockstep the
    sim does not wait and this only reports the current tick.
    """

    def __init__(self, bus: Bus, keys: Keys, name: str, *, timeout: float = 10.0):
        self.bus, self.keys, self.name, self.timeout = bus, keys, name, timeout
        self._clocks: queue.SimpleQueue = queue.SimpleQueue()
        self._entities: list = []

    def __enter__(self) -> int:
        self._entities.append(self.bus.session.declare_subscriber(
            self.keys.clock, lambda sample: self._clocks.put(sample.payload.to_bytes())))
        wait_for_links_to_settle(self.bus.session)
        self._entities.append(self.bus.session.liveliness().declare_token(self.keys.lockstep_participant(self.name)))
        # The sim repeats its current tick when we join; drain to the newest.
        try:
            payload = self._clocks.get(timeout=self.timeout)
        except queue.Empty:
            raise TimeoutError(f"no sim clock within {self.timeout:g} s: is the sim running?") from None
        time.sleep(0.05)
        while not self._clocks.empty():
            payload = self._clocks.get_nowait()
        return msgspec.msgpack.decode(payload, type=Clock).stamp_ns

    def __exit__(self, *_exc: object) -> None:
        for entity in reversed(self._entities):
            entity.undeclare()
        self._entities.clear()


class LockstepParticipant:
    def __init__(self, bus: Bus, keys: Keys, name: str):
        self.name = name
        # Declare the ack publisher before the token: when the sim sees the token, our
        # acknowledgements (and the subscriptions declared before this) already route.
        self._ack = bus.publisher(keys.lockstep_ack(name), must_arrive=True)
        self._last: TickAck | None = None
        wait_for_links_to_settle(bus.session)
        bus.declare_token(keys.lockstep_participant(name))

    def ack(self, stamp_ns: int, *, commanded: bool = False) -> None:
        """Done with this tick; `commanded` if a wheel command stamped `stamp_ns` was sent."""
        self._last = TickAck(stamp_ns=stamp_ns, participant=self.name, commanded=commanded)
        self._ack.put(self._last)

    def answered(self, stamp_ns: int) -> bool:
        """Whether we already acknowledged this tick. The sim repeats a tick it is still
        waiting on: what we sent in the moment our links came up may have found no
        subscriber yet, so a repeat of an answered tick is answered again."""
        return self._last is not None and self._last.stamp_ns == stamp_ns

    def ack_again(self) -> None:
        self._ack.put(self._last)
