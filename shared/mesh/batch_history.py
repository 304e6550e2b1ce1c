"""The recent batches of a stream, kept by its publisher and handed to consumers that
missed them.

The sim answers `sim/history` with its `state` rows and the odometry `odom/history` with
its `odom/batch` rows (a `HistoryRequest`: the rows after a stamp). A consumer that
restarts, or that sees rows missing (a tick number that does not follow the one before),
asks for what it missed instead of integrating a gap or recording a hole. (zenoh-ext's
advanced publisher cache was tried first: a subscriber declared while the sim streams
got its history in some starts and not in others, with peers and with clients.)
"""

from __future__ import annotations

import bisect
import logging
import threading
import time
from collections import deque

import msgspec

from shared.contract.messages import HistoryRequest, OdometryBatch, StateBatch, rows_after
from shared.mesh.bus import BadRequest, Bus, RequestError, encode
from shared.mesh.session import Interrupted

HISTORY_ROWS = 36_000  # rows kept: 600 s of sim time at 60 Hz, about 4 MB encoded
MAX_ROWS_PER_REPLY = 6_000
CHUNK_ROWS = 600  # batches kept are merged into chunks of up to this many rows, once, by the reader
MERGED_PER_ANSWER = 6_000  # rows merged before one reply at most: a first reply after a long run stays short
RETRY_FIRST_S, RETRY_MAX_S = 0.25, 4.0
log = logging.getLogger("wheelmesh.history")


class BatchHistory:
    """The batches published on one stream, as sent (encoded), answered by stamp; the
    oldest go once more than `capacity` rows are kept. A batch can be a single row
    (a sim that waits every tick), so the bound is in rows, and the batches are kept
    encoded (about 110 bytes per row of state) and decoded only to answer. `answer` may
    run on another thread than `add` (shared/mesh/read_queries.py).

    A reply decodes every batch it spans: 6000 one-row batches (a closed loop's) took
    about 60 ms of the sim's CPU, 30-row ones 10 ms. So the answering side merges runs
    of small batches into chunks of up to CHUNK_ROWS rows as it answers (each row once;
    `add`, on the publisher's thread, only appends), and a reply then decodes ten chunks."""

    def __init__(self, batch_type: type[StateBatch | OdometryBatch], capacity: int = HISTORY_ROWS):
        self.decoder = msgspec.msgpack.Decoder(batch_type)
        self.capacity = capacity
        self.batches: deque[tuple[int, int, bytes]] = deque()  # (newest stamp, rows, payload)
        self.rows = 0
        self._lock = threading.Lock()

    def add(self, batch: StateBatch | OdometryBatch, payload: bytes) -> None:
        with self._lock:
            self.batches.append((batch.stamp_ns[-1], len(batch.stamp_ns), payload))
            self.rows += len(batch.stamp_ns)
            while self.rows > self.capacity:
                self.rows -= self.batches.popleft()[1]

    def answer(self, request: HistoryRequest) -> StateBatch | OdometryBatch:
        if not 1 <= request.max_rows <= MAX_ROWS_PER_REPLY:
            raise BadRequest(f"max_rows must be between 1 and {MAX_ROWS_PER_REPLY}, got {request.max_rows}")
        self.compact()
        with self._lock:
            batches = list(self.batches)  # about 1,200 references: the lock is held for microseconds
        if not batches:
            raise BadRequest("nothing published yet")
        wanted, rows, counted_to = [], 0, request.after_stamp_ns
        for newest, _count, payload in batches:
            if newest > counted_to:
                batch = self.decoder.decode(payload)
                wanted.append(batch)
                rows += len(batch.stamp_ns) - bisect.bisect_right(batch.stamp_ns, counted_to)  # each stamp once
                counted_to = newest
                if rows >= request.max_rows:
                    break
        if not wanted:  # nothing after: an empty batch of the stream's type
            wanted = [self.decoder.decode(batches[-1][2])]
        return rows_after(wanted, request.after_stamp_ns, request.max_rows)

    def rows_after(self, request: HistoryRequest) -> int:
        """About how many rows `answer(request)` will hold (what the index says, undecoded)."""
        rows = 0
        with self._lock:
            for newest, count, _ in reversed(self.batches):
                if newest <= request.after_stamp_ns or rows >= request.max_rows:
                    break
                rows += count
        return min(rows, request.max_rows)

    def compact(self) -> None:
        """Merge each run of consecutive batches that fits in CHUNK_ROWS into one. The
        merging is done outside the lock; a run the publisher dropped meanwhile (the
        oldest go) is left alone."""
        with self._lock:
            batches = list(self.batches)
        budget = MERGED_PER_ANSWER
        for run in _runs_to_merge(batches):
            if budget <= 0:
                return
            budget -= sum(count for _, count, _ in run)
            merged = rows_after([self.decoder.decode(payload) for _, _, payload in run], -1, CHUNK_ROWS)
            chunk = (merged.stamp_ns[-1], len(merged.stamp_ns), encode(merged))
            with self._lock:
                entries = list(self.batches)
                try:
                    start = entries.index(run[0])
                except ValueError:
                    continue  # dropped as the oldest meanwhile
                entries[start:start + len(run)] = [chunk]
                self.batches = deque(entries)
                self.rows -= sum(count for _, count, _ in run) - chunk[1]  # a repeated row goes


def _runs_to_merge(batches: list[tuple[int, int, bytes]]) -> list[list[tuple[int, int, bytes]]]:
    """Runs of two or more consecutive batches whose rows fit in one chunk."""
    runs, run, rows = [], [], 0
    for entry in batches:
        if run and rows + entry[1] > CHUNK_ROWS:
            if len(run) > 1:
                runs.append(run)
            run, rows = [], 0
        run.append(entry)
        rows += entry[1]
    if len(run) > 1 and rows >= CHUNK_ROWS // 2:  # the newest run grows: merged once it is half full
        runs.append(run)
    return runs


def fetch_history(bus: Bus, key: str, batch_type: type, after_stamp_ns: int, before_stamp_ns: int | None = None,
                  *, timeout: float = 5.0, patience: float = 0.0) -> list:
    """The batches of rows after `after_stamp_ns` (and before `before_stamp_ns`) that the
    publisher on `key` still has, oldest first. A query that gets no answer (a link not
    back yet after a cut: its transport reopens seconds after packets flow again) is asked
    again, after 0.25 s, then twice as long each time up to 4 s, for `patience` wall
    seconds in all; RequestError after that."""
    batches = []
    deadline = time.monotonic() + patience
    backoff = RETRY_FIRST_S
    while True:
        try:
            reply = bus.request(key, HistoryRequest(after_stamp_ns=after_stamp_ns, max_rows=MAX_ROWS_PER_REPLY),
                                batch_type, timeout=timeout)
        except RequestError as exc:
            if time.monotonic() + backoff > deadline:
                raise
            log.info("%s; asking again in %g s", exc, backoff)
            if bus.stop.wait(backoff):
                raise Interrupted(f"{key}: stopped while fetching missed rows") from exc
            backoff = min(2 * backoff, RETRY_MAX_S)
            continue
        count = len(reply.stamp_ns)
        wanted = count if before_stamp_ns is None else sum(1 for stamp in reply.stamp_ns if stamp < before_stamp_ns)
        if wanted:
            batches.append(reply if wanted == count else rows_after([reply], after_stamp_ns, wanted))
            after_stamp_ns = reply.stamp_ns[wanted - 1]
        if wanted < count or not count:  # past `before_stamp_ns`, or nothing more
            return batches
