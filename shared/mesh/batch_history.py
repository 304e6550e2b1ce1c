"""The recent batches of a stream, kept by its publisher and handed to consumers that
missed them.

The sim answers `sim/history` with its `state` rows and the odometry `odom/history` with
its `odom/batch` rows (a `HistoryRequest`: the rows after a stamp). A consumer that
restarts, or that sees rows missing (a tick number that does not follow the one before),
asks for what it missed instead of integrating a gap or recording a hole. (zenoh-ext's
advanced publisher cache was tried first: a subscriber declared while the sim streams
got its history in some starts and not in others, measured with peers and clients.)
"""

from __future__ import annotations

from collections import deque

from shared.contract.messages import HistoryRequest, OdometryBatch, StateBatch, rows_after
from shared.mesh.bus import BadRequest, Bus

# 2,000 batches are at least 200 s of sim time at 60 Hz (batches of 6 rows in closed loop,
# of 30 in open loop), a few MB.
HISTORY_BATCHES = 2_000
MAX_ROWS_PER_REPLY = 6_000


class BatchHistory:
    """The last `capacity` batches published on one stream, answered by stamp."""

    def __init__(self, capacity: int = HISTORY_BATCHES):
        self.batches: deque[StateBatch | OdometryBatch] = deque(maxlen=capacity)

    def add(self, batch: StateBatch | OdometryBatch) -> None:
        self.batches.append(batch)

    def clear(self) -> None:
        self.batches.clear()

    def answer(self, request: HistoryRequest) -> StateBatch | OdometryBatch:
        if not 1 <= request.max_rows <= MAX_ROWS_PER_REPLY:
            raise BadRequest(f"max_rows must be between 1 and {MAX_ROWS_PER_REPLY}, got {request.max_rows}")
        rows = rows_after(list(self.batches), request.after_stamp_ns, request.max_rows)
        if rows is None:
            raise BadRequest("nothing published yet")
        return rows


def fetch_history(bus: Bus, key: str, batch_type: type, after_stamp_ns: int, before_stamp_ns: int | None = None,
                  *, timeout: float = 5.0) -> list:
    """The batches of rows after `after_stamp_ns` (and before `before_stamp_ns`) that the
    publisher on `key` still has, oldest first; RequestError if it does not answer."""
    batches = []
    while True:
        reply = bus.request(key, HistoryRequest(after_stamp_ns=after_stamp_ns, max_rows=MAX_ROWS_PER_REPLY),
                            batch_type, timeout=timeout)
        count = len(reply.stamp_ns)
        wanted = count if before_stamp_ns is None else sum(1 for stamp in reply.stamp_ns if stamp < before_stamp_ns)
        if wanted:
            batches.append(reply if wanted == count else rows_after([reply], after_stamp_ns, wanted))
            after_stamp_ns = reply.stamp_ns[wanted - 1]
        if wanted < count or count < MAX_ROWS_PER_REPLY:
            return batches
