"""The participant side of lockstep stepping (the sim's side is `shared.core.barrier`).

A participant declares a liveliness token `wheelmesh/<robot>/@lockstep/participants/<name>`
and, after it has done (and published) everything it does for a sim tick, acknowledges
that tick's stamp on `wheelmesh/<robot>/@lockstep/ack/<name>`. Both live under a verbatim
`@lockstep` chunk, which `wheelmesh/<robot>/**` does not match, so the per-tick protocol
traffic reaches only the sim. Zenoh delivers in order per key but not across keys, so
nothing here relies on one message overtaking another: everything carries the stamp of
the tick it belongs to. A simulator in lockstep advances only when every live
participant has acknowledged the current tick; one that closes its session drops out of
the barrier on its own. Outside lockstep the acknowledgements are simply not read.
"""

from __future__ import annotations

import queue
import time

from shared.contract.keys import Keys
from shared.contract.messages import Clock, Odometry, TickAck, WheelCommand
from shared.mesh.bus import STOP_POLL_S, Bus, RequestError
from shared.mesh.session import Interrupted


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
        self._entities.append(self.bus.subscribe_to(self.keys.clock, Clock, self._clocks))
        self.bus.settle()
        self._entities.append(self.bus.declare_token(self.keys.lockstep_participant(self.name)))
        # The sim repeats its current tick when we join; drain to the newest.
        deadline = time.monotonic() + self.timeout
        while True:
            try:
                clock = self._clocks.get(timeout=STOP_POLL_S)
                break
            except queue.Empty:
                if self.bus.stop.is_set():
                    raise Interrupted("stopped while waiting for the sim's clock") from None
                if time.monotonic() > deadline:
                    raise TimeoutError(f"no sim clock within {self.timeout:g} s: is the sim running?") from None
        time.sleep(0.05)
        while not self._clocks.empty():
            clock = self._clocks.get_nowait()
        return clock.stamp_ns

    def __exit__(self, *_exc: object) -> None:
        for entity in reversed(self._entities):
            self.bus.undeclare(entity)
        self._entities.clear()


class LockstepParticipant:
    """Joins the barrier as `name`; `command()` and `ack()` answer a tick, `answer_repeat()`
    answers a tick the sim publishes again."""

    def __init__(self, bus: Bus, keys: Keys, name: str, *, commands: bool = False):
        self.name = name
        self._commands = bus.publisher(keys.cmd_wheels) if commands else None  # with `commands` only
        # Declare the ack publisher before the token: when the sim sees the token, our
        # acknowledgements (and the subscriptions declared before this) already route.
        self._ack = bus.publisher(keys.lockstep_ack(name), must_arrive=True)
        self._last: TickAck | None = None
        self._last_command: WheelCommand | None = None
        bus.settle()
        bus.declare_token(keys.lockstep_participant(name))

    def command(self, command: WheelCommand) -> None:
        """Publish the wheel command for the tick it is stamped with (ack it afterwards
        with `commanded=True`)."""
        self._last_command = command
        self._commands.put(command)

    def ack(self, stamp_ns: int, *, commanded: bool = False) -> None:
        """Done with this tick; `commanded` if a wheel command stamped `stamp_ns` was sent."""
        self._last = TickAck(stamp_ns=stamp_ns, participant=self.name, commanded=commanded)
        self._ack.put(self._last)

    def answer_repeat(self, stamp_ns: int) -> None:
        """The sim published the tick at `stamp_ns` again: it is still waiting on it. If we
        answered it, what we sent in the moment our links came up may have found no
        subscriber yet, so the command and the acknowledgement go out again."""
        if self._last is None or self._last.stamp_ns != stamp_ns:
            return
        if self._last_command is not None and self._last_command.stamp_ns == stamp_ns:
            self._commands.put(self._last_command)
        self._ack.put(self._last)


def latest_odometry(bus: Bus, keys: Keys) -> Odometry | None:
    """Ask the odometry for its latest pose: a sample published while a new peer link came
    up can miss us (the only loss Zenoh allows here). None if it does not answer."""
    try:
        return bus.request(keys.odom_pose, None, Odometry, timeout=1.0)
    except RequestError:
        return None
