"""The Rerun recorder on a fake bus: what it subscribes to, and its stream follower
(services/nodes/recorder/follow.py):
rows that wait behind a gap still being fetched are not lost when the recorder stops; and the
path it keeps for the picture, in bounded memory."""

from __future__ import annotations

import logging

from test_nodes import odometry, stamp, state

from services.nodes.recorder.follow import StreamFollower
from shared.contract.keys import Keys
from shared.mesh.session import Interrupted

from fakes import FakeBus

KEYS = Keys("diffbot")


def follower(bus: FakeBus) -> tuple[StreamFollower, list[list[int]], list[list[int]]]:
    states, odometries = [], []
    follow = StreamFollower(bus, KEYS, logging.getLogger("test"),
                            record_state=lambda batch, first: states.append(batch.tick[first:]),
                            record_odometry=lambda batch: odometries.append(batch.stamp_ns))
    return follow, states, odometries


def test_rows_behind_a_gap_not_fetched_yet_are_recorded_at_stop_after_a_hole():
    bus = FakeBus()  # no sim/history answers: the gap's fetch fails, and is tried again later
    follow, states, odometries = follower(bus)
    follow.on_state(state([0, 1, 2]))
    assert follow.gap is not None and states == []
    follow.on_state(state([3, 4]))
    follow.on_odometry(odometry([3, 4]))
    assert states == [] and odometries == []  # waiting behind the gap
    follow.finish()
    assert follow.gap is None and follow.backlog is None
    assert states == [[0, 1, 2], [3, 4]] and odometries == [[stamp(3), stamp(4)]]
    follow.on_state(state([5]))  # and following goes on
    assert states[-1] == [5]


def test_finish_without_a_gap_changes_nothing():
    follow, states, _odometries = follower(FakeBus())
    follow.finish()
    assert states == [] and follow.gap is None


def test_a_path_for_the_picture_keeps_bounded_memory_evenly_spread_whatever_the_run():
    """A day at 60 Hz (5 million poses) keeps at most the limit, spread evenly in time,
    from the first pose to the newest."""
    from services.nodes.recorder.track import DecimatedPath

    path = DecimatedPath(limit=1000)
    for start in range(0, 5_184_000, 6_000):  # batches, as the odometry's
        path.extend((float(i), 0.0) for i in range(start, start + 6_000))
        assert len(path.points) <= 1001
    kept = [x for x, _ in path.points]
    assert 500 <= len(kept) <= 1001 and kept[0] == 0.0 and kept[-1] == 5_183_999.0
    steps = {b - a for a, b in zip(kept[:-2], kept[1:-1], strict=True)}
    assert steps == {float(path.stride)}  # evenly spread, the newest point apart


def test_a_stop_while_a_history_is_asked_loses_no_row_that_came():
    """The stop interrupts a fetch (the recorder's last handling of its inbox asks the
    histories too): the follower gives up the fetch, and the rows it was given are handed on,
    the gap's as a hole. Raised on, the interruption ended a recorder's stop before its last
    flush, and a restarted recorder's segment held none of the rows it had caught up on."""
    def stopping(_request):
        raise Interrupted("stopped while waiting for a reply")

    bus = FakeBus()
    bus.responders[KEYS.sim_history] = bus.responders[KEYS.odom_history] = stopping
    follow, states, odometries = follower(bus)
    follow.on_odometry(odometry([3, 4]))  # the first: what came before it is asked for
    assert odometries == [[stamp(3), stamp(4)]]
    follow.on_state(state([5, 6]))  # the first: a gap from the start
    assert follow.gap is not None
    follow.finish()
    assert states == [[5, 6]] and follow.gap is None


def test_the_recorder_receives_what_it_records_and_not_the_per_tick_keys(tmp_path):
    """The sim's and the odometry's per-tick keys repeat a batch's newest row: the recorder
    does not subscribe to them (each delivery costs it CPU for nothing), and still gets the
    batches and an estimator of your own's."""
    import threading

    from services.nodes.recorder.service import Recorder
    from shared.contract.messages import Clock

    bus = FakeBus()
    recorder = Recorder(bus, KEYS, threading.Event(), tmp_path / "mission.rrd")
    bus.put(KEYS.clock, Clock(stamp_ns=stamp(1), tick=1))
    bus.put(KEYS.state, state([0, 1]))
    bus.put(KEYS.odom_batch, odometry([0, 1]))
    bus.put(KEYS.estimate_batch("euler"), odometry([0, 1]))
    recorder.handle_pending()
    assert sorted(bus.counts()[0]) == sorted([KEYS.state, KEYS.odom_batch, KEYS.estimate_batch("euler")])
    recorder.on_stop()


def test_a_gaps_state_rows_are_kept_while_the_odometry_does_not_answer_yet():
    """After a cut, the sim's host answers before the odometry's: the gap's state rows go on
    at once, the odometry's are asked again, and a stop meanwhile keeps the state rows (the
    recording of a host cut for 5 s lost 5,958 ticks the sim had given it)."""
    bus = FakeBus()
    follow, states, odometries = follower(bus)
    def sim_has(ticks):  # the sim's history: the rows after the request's stamp
        return lambda request: state([t for t in ticks if stamp(t) > request.after_stamp_ns])

    follow.on_state(state([0, 1]))  # the first batch: a gap from the start, which the sim answers
    bus.responders[KEYS.sim_history] = sim_has([0, 1])
    follow.fill_gap()
    assert follow.gap is None and states == [[0, 1]]
    bus.responders[KEYS.sim_history] = sim_has([0, 1, 2, 3, 4, 5, 6])
    follow.on_state(state([5, 6]))  # ticks 2-4 missed: fetched at once
    assert states == [[0, 1], [2, 3, 4]] and follow.gap is not None  # the odometry did not answer
    assert bus.requests[KEYS.odom_history]
    follow.finish()
    assert states == [[0, 1], [2, 3, 4], [5, 6]] and follow.gap is None
    assert bus.missed == {}  # nothing of the sim's missed
