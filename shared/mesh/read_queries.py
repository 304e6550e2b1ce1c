"""Read-only queries answered off a node's own thread, at a bounded cost: reads cost their
askers, never the node's work (the sim's clock, the odometry's stream).

A node that owns time (the sim) or that a closed loop waits for (the odometry) answers
descriptions, statistics and histories here: on a thread of its own, one query at a time,
from a queue of at most MAX_PENDING (a query beyond it gets "busy" at once), spending at
most ROWS_PER_S rows of history and CPU_SHARE of a core a wall second (a query beyond the
budget waits here, not in the node). Zenoh does not tell a queryable who asks, so the
budget is per node, not per asker: a greedy reader can slow other readers, never the node.

Why a CPU share: the reader thread holds the GIL while it builds a reply, and the node's
own thread then waits for it at every wake-up. Measured on the sim, closed loop, four
readers asking 6000 rows in a loop: each reply's 15 ms of the reader's CPU cost the lap
about 45 ms (a lap 1.95x an unflooded one at the rows budget alone); two readers asking in
a loop on the sim's own thread took a one-lap secure demo from 3.4 s to a timeout.

Handlers read what the node writes on its own thread: they must read it whole (a
reference swapped at once, or under the owner's lock, e.g. BatchHistory's).
"""

from __future__ import annotations

import contextlib
import ctypes
import itertools
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

from shared.contract.messages import Message
from shared.mesh.bus import BadRequest, Bus, QueryEvent

MAX_PENDING = 16  # read queries waiting at once
ROWS_PER_S = 60_000  # history rows answered a wall second: 10 replies of 6000 rows, about 10 % of a core
BURST_ROWS = 12_000  # rows that may go at once after a quiet spell (two full replies)
CPU_SHARE = 0.05  # of one core, that the reader thread may spend a wall second
CPU_BURST_S = 0.05  # CPU seconds that may go at once after a quiet spell (a few replies)
SMALL_ROWS = 600  # a query of at most this many rows is answered first, and on credit:
SMALL_CREDIT_S = 0.05  # the CPU seconds its share may be overdrawn by for it
POLL_S = 0.1
JOIN_TIMEOUT_S = 2.0
PR_SET_NAME = 15


class ReadQueries:
    """The read queries of one node. Before `start()` (a node driven tick by tick in a
    test) `answer_pending()` answers them on the caller's thread."""

    def __init__(self, name: str, bus: Bus, stop: threading.Event):
        self.name = name
        self.bus = bus
        self.stop = stop
        # (estimated rows, arrival, query): the small first, so that a catch-up of a few
        # rows or a stats query never waits behind a flood of whole-history reads
        self._queue: queue.PriorityQueue[tuple[int, int, QueryEvent]] = queue.PriorityQueue()
        # One count of arrivals for every key served here: the tie-break of equal estimates
        # must be unique across keys, or two entries compare their events (a TypeError in
        # Zenoh's callback, the query never answered: a fleet's sim/info timed out).
        self._arrivals = itertools.count()
        self._rows = TokenBucket(ROWS_PER_S, BURST_ROWS)
        self._cpu = TokenBucket(CPU_SHARE, CPU_BURST_S)
        self._thread: threading.Thread | None = None

    def serve(self, key: str, request_type: type[Message] | None, handler: Callable[[Any], Message], *,
              rows: Callable[[Message], int] | None = None, estimate: Callable[[Any], int] | None = None) -> None:
        """Answer queries on `key` here; `rows(reply)`: the history rows a reply spends,
        `estimate(request)`: the rows it will hold, told cheaply before it is answered."""

        def costed(request: Any) -> Message:
            reply = handler(request)
            if rows is not None:
                self._spend(rows(reply))
            return reply

        self.bus.serve(key, request_type, costed, _Admission(self._queue, estimate, self._arrivals))

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, name=f"{self.name}-reads", daemon=True)
            self._thread.start()

    def join(self, timeout: float = JOIN_TIMEOUT_S) -> None:
        """Wait for the reader thread to end (after `stop`): the reply it may be sending
        goes out before the session closes (a session closed under one aborted the process)."""
        if self._thread is not None:
            self._thread.join(timeout)

    def answer_pending(self) -> None:
        """Answer what waits, on this thread (only while no reader thread runs)."""
        if self._thread is None:
            while not self._queue.empty():
                self._queue.get_nowait()[2].answer()

    def _loop(self) -> None:
        _name_os_thread(f"{self.name}-reads")
        while not self.stop.is_set():
            try:
                rows, _, event = self._queue.get(timeout=POLL_S)
            except queue.Empty:
                continue
            # A small query may be answered on credit, a large one only out of what is saved.
            self.stop.wait(self._cpu.wait_for(-SMALL_CREDIT_S if rows <= SMALL_ROWS else 0.0))
            started = time.thread_time()
            try:
                event.answer()
            except Exception:  # the session closed under a reply at shutdown: nothing to answer
                if not self.stop.is_set():
                    raise
            self._cpu.spend(time.thread_time() - started)

    def _spend(self, rows: int) -> None:
        """Take `rows` from the budget; wait here (the asker's time) while it is overdrawn."""
        self._rows.spend(rows)
        if self._thread is not None:
            self.stop.wait(self._rows.wait_for(0.0))


class TokenBucket:
    """A budget of `rate` a wall second, at most `burst` saved up; it may be overdrawn
    (a spend is what was used, known only after), and is then paid back by waiting."""

    def __init__(self, rate: float, burst: float):
        self.rate = rate
        self.burst = burst
        self._tokens = float(burst)
        self._refilled = time.monotonic()

    def spend(self, amount: float) -> None:
        self._refill()
        self._tokens -= amount

    def wait_for(self, floor: float) -> float:
        """The wall seconds until the budget is back to `floor` (0 if it is there)."""
        self._refill()
        return max(0.0, (floor - self._tokens) / self.rate)

    def _refill(self) -> None:
        now = time.monotonic()
        self._tokens = min(self.burst, self._tokens + (now - self._refilled) * self.rate)
        self._refilled = now


def _name_os_thread(name: str) -> None:
    """Give the calling thread `name` in the OS too (Linux: /proc/<pid>/task/<tid>/comm,
    top -H), so that its CPU can be told from the node's; nothing elsewhere."""
    try:
        libc = ctypes.CDLL(None)
        libc.prctl(PR_SET_NAME, name.encode()[:15], 0, 0, 0)
    except (OSError, AttributeError):
        pass


class _Admission:
    """The inbox `Bus.serve` puts queries into: a query beyond MAX_PENDING is answered
    "busy" at once on Zenoh's thread (cheap), so a flood queues nothing."""

    def __init__(self, pending: queue.PriorityQueue, estimate: Callable[[Any], int] | None,
                 arrivals: itertools.count):
        self._pending = pending
        self._estimate = estimate
        self._arrivals = arrivals

    def put(self, event: QueryEvent) -> None:
        if self._pending.qsize() >= MAX_PENDING:
            event.bus.count_malformed(f"{event.key} (busy)", "a read query beyond the queue: answered busy")
            event.reply_error(f"busy: {MAX_PENDING} read queries are waiting; ask again later")
            return
        rows = 0
        if self._estimate is not None:
            with contextlib.suppress(BadRequest):  # answered (with the error) as a small one
                rows = self._estimate(event.request())
        self._pending.put((rows, next(self._arrivals), event))
