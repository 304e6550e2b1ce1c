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

from shared.bus import Bus
from shared.keys import Keys
from shared.messages import TickAck
from shared.zenoh_session import wait_for_links_to_settle


class LockstepParticipant:
    def __init__(self, bus: Bus, keys: Keys, name: str):
        self.name = name
        # Declare the ack publisher before the token: when the sim sees the token, our
        # acknowledgements (and the subscriptions declared before this) already route.
        self._ack = bus.publisher(keys.lockstep_ack(name), must_arrive=True)
        wait_for_links_to_settle(bus.session)
        bus.declare_token(keys.lockstep_participant(name))

    def ack(self, stamp_ns: int, *, commanded: bool = False) -> None:
        """Done with this tick; `commanded` if a wheel command stamped `stamp_ns` was sent."""
        self._ack.put(TickAck(stamp_ns=stamp_ns, participant=self.name, commanded=commanded))
