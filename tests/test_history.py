"""The batches a publisher keeps (shared/mesh/batch_history.py): small batches merged into
chunks as they are answered, with the same answers as before, whatever the request."""

import itertools
import queue
import random
import threading

from shared.contract.messages import Clock, HistoryRequest, StateBatch, rows_after
from shared.mesh import batch_history, read_queries
from shared.mesh.batch_history import BatchHistory
from shared.mesh.bus import encode

from fakes import FakeBus

FLOAT_COLUMNS = ("left_position", "right_position", "left_velocity", "right_velocity", "x", "y", "theta", "v",
                 "omega", "command_left", "command_right")


def state(ticks: list[int]) -> StateBatch:
    return StateBatch(stamp_ns=[t * 1000 for t in ticks], tick=ticks, joints=["l", "r"],
                      **{name: [t + i / 100 for t in ticks] for i, name in enumerate(FLOAT_COLUMNS)},
                      contacts=[[] for _ in ticks], epoch=7)


def filled(sizes: list[int], *, repeat_newest: bool = False) -> BatchHistory:
    """A history of batches of `sizes` rows; `repeat_newest`: each batch starts with the
    previous one's newest row again, as the sim publishes for a late joiner."""
    history, tick = BatchHistory(StateBatch), 0
    for size in sizes:
        ticks = list(range(tick - 1 if repeat_newest and tick else tick, tick + size))
        batch = state(ticks)
        history.add(batch, encode(batch))
        tick += size
    return history


def test_merged_chunks_answer_the_rows_after_the_stamp_whatever_the_request():
    rng = random.Random(5)
    sizes = [rng.choice([1, 1, 1, 6, 30]) for _ in range(3000)]
    every_row = state(list(range(sum(sizes))))
    for repeat in (False, True):
        history = filled(sizes, repeat_newest=repeat)
        before = len(history.batches)
        for _ in range(10):
            history.compact()
        assert len(history.batches) < before / 10
        if not repeat:  # (a repeated row is counted until its batch is merged)
            assert history.rows == sum(sizes)
        for _ in range(40):
            request = HistoryRequest(after_stamp_ns=rng.randrange(-1, sum(sizes) * 1000),
                                     max_rows=rng.choice([1, 7, 6000]))
            assert history.answer(request) == rows_after([every_row], request.after_stamp_ns, request.max_rows)


def test_a_chunk_never_holds_more_than_chunk_rows_and_the_newest_rows_stay_whole():
    history = filled([1] * 5000)
    for _ in range(20):
        history.compact()
    counts = [count for _, count, _ in history.batches]
    assert max(counts) <= batch_history.CHUNK_ROWS and sum(counts) == 5000
    newest = history.answer(HistoryRequest(after_stamp_ns=4990 * 1000, max_rows=100))
    assert newest.tick == list(range(4991, 5000))


def test_one_answer_merges_a_bounded_number_of_rows():
    history = filled([1] * 30_000)
    history.answer(HistoryRequest(after_stamp_ns=29_990_000, max_rows=5))
    merged = 30_000 - len(history.batches)
    assert 0 < merged <= batch_history.MERGED_PER_ANSWER


def test_merging_beside_a_publisher_that_adds_and_drops_loses_no_row():
    history = BatchHistory(StateBatch, capacity=3000)
    done, tick = threading.Event(), [0]

    def publish() -> None:
        while tick[0] < 20_000:
            batch = state([tick[0]])
            history.add(batch, encode(batch))
            tick[0] += 1
        done.set()

    publisher = threading.Thread(target=publish)
    publisher.start()
    while not done.is_set():
        history.compact()
    publisher.join()
    history.compact()
    ticks = [t for _, _, payload in history.batches for t in history.decoder.decode(payload).tick]
    assert ticks == list(range(ticks[0], 20_000)) and 3000 - batch_history.CHUNK_ROWS <= len(ticks) <= 3000
    assert history.rows == len(ticks)


class _Query:
    def __init__(self, rows: int):
        self.rows = rows

    def request(self) -> HistoryRequest:
        return HistoryRequest(after_stamp_ns=-1, max_rows=self.rows)


def test_read_queries_answer_the_smallest_first_whatever_came_before():
    pending = queue.PriorityQueue()
    admission = read_queries._Admission(pending, lambda request: request.max_rows, itertools.count())
    for rows in (6000, 6000, 5, 6000, 1):
        admission.put(_Query(rows))
    assert [pending.get_nowait()[2].rows for _ in range(5)] == [1, 5, 6000, 6000, 6000]


def test_queries_of_several_keys_with_equal_estimates_all_wait_their_turn():
    """The keys a node serves share one queue: equal estimates are told apart by arrival,
    counted across keys (each key counting its own made two entries equal up to their
    events, and the query was lost in a TypeError; 16 robots' sim/info timed out)."""
    reads = read_queries.ReadQueries("sim", FakeBus(), threading.Event())
    for key in ("a/info", "b/info", "c/stats"):
        reads.serve(key, None, lambda _request: Clock(stamp_ns=1))
    for key in ("a/info", "b/info", "c/stats", "a/info"):
        reads.bus.query(key)
    assert reads._queue.qsize() == 4


def test_the_history_tells_the_rows_of_an_answer_before_answering():
    history = filled([30] * 100)
    assert history.rows_after(HistoryRequest(after_stamp_ns=-1, max_rows=6000)) == 3000
    assert history.rows_after(HistoryRequest(after_stamp_ns=2969 * 1000, max_rows=6000)) == 30  # its batch
    assert history.rows_after(HistoryRequest(after_stamp_ns=-1, max_rows=45)) == 45
