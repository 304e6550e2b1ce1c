"""The typed bus on one real Zenoh session (its samples delivered locally): what it counts
per key, off every subscription's own thread, and what it drops; and a request answered by
one peer process while another holds it unanswered."""

from __future__ import annotations

import queue
import subprocess
import sys
import time

import msgspec
import pytest

from shared.contract.messages import Clock
from shared.mesh.bus import BoundedCounter, Bus
from shared.mesh.session import build_config, free_port, open_session

from conftest import REPO, wait_for


@pytest.fixture
def bus():
    bus = Bus(open_session(build_config(listen=[f"tcp/127.0.0.1:{free_port()}"], connect=[])))
    yield bus
    bus.close()


def test_counts_add_up_every_subscription_and_a_delete_is_neither_received_nor_malformed(bus: Bus):
    one, every = queue.SimpleQueue(), queue.SimpleQueue()
    bus.subscribe_to("t/clock", Clock, one)  # a key of its own
    bus.subscribe_keyed("t/*", Clock, every)  # and a wildcard over it and another
    for stamp in (1, 2, 3):
        bus.session.put("t/clock", msgspec.msgpack.encode(Clock(stamp_ns=stamp)))
    bus.session.put("t/other", msgspec.msgpack.encode(Clock(stamp_ns=4)))
    bus.session.put("t/other", b"\xc1")  # no msgpack
    bus.session.delete("t/clock")
    wait_for(lambda: bus.counts()[1], timeout=5, what="the malformed sample counted")
    wait_for(lambda: every.qsize() == 4 and one.qsize() == 3, timeout=5, what="the samples")
    received, malformed, missed = bus.counts()
    assert received == {"t/clock": 6, "t/other": 2}  # 3 + 3 on two subscriptions; 1 well formed, 1 not
    assert malformed == {"t/other": 1} and missed == {}
    assert [one.get_nowait().stamp_ns for _ in range(3)] == [1, 2, 3]


def test_a_flood_of_distinct_keys_is_counted_under_a_bounded_number_of_keys(bus: Bus):
    inbox = queue.SimpleQueue()
    bus.subscribe_keyed("flood/*", Clock, inbox)
    bus.subscribe_keyed("flood/**", Clock, inbox)  # two wildcard subscriptions, counted apart, added up
    for index in range(300):
        bus.session.put(f"flood/{index}", msgspec.msgpack.encode(Clock(stamp_ns=index + 1)))
    wait_for(lambda: inbox.qsize() == 600, timeout=10, what="every sample")
    received = bus.counts()[0]
    assert len(received) == BoundedCounter.MAX_COUNTED_KEYS + 1
    assert sum(received.values()) == 600


def test_two_subscriptions_of_one_key_count_each_sample_once_each(bus: Bus):
    first, second = queue.SimpleQueue(), queue.SimpleQueue()
    bus.subscribe_to("twice/clock", Clock, first)
    bus.subscribe_to("twice/clock", Clock, second)
    bus.subscribe_to("never/clock", Clock, first)  # nothing comes: no key with a count of 0
    bus.session.put("twice/clock", msgspec.msgpack.encode(Clock(stamp_ns=1)))
    wait_for(lambda: first.qsize() == 1 and second.qsize() == 1, timeout=5, what="both deliveries")
    assert bus.counts()[0] == {"twice/clock": 2}


ANSWERING_PEER = """
import sys, time
import msgspec
from shared.contract.messages import Clock
from shared.mesh.session import build_config, open_session
session = open_session(build_config(connect=[sys.argv[1]]))
held = []
if sys.argv[2] == "answers":
    session.declare_queryable("race/answer", lambda query: query.reply(
        "race/answer", msgspec.msgpack.encode(Clock(stamp_ns=7))))
else:  # each query kept: its final reply never goes (a route whose far end never settles)
    session.declare_queryable("race/answer", held.append)
print("ready", flush=True)
time.sleep(120)
"""


@pytest.mark.integration
def test_a_request_gets_the_answer_at_once_while_another_route_never_ends():
    """After a cut, a peer's query can go both to the hub, which answers within a
    millisecond, and to a peer whose side never sends its final reply. Zenoh's default
    consolidation held the answer until every route ended and dropped it at the timeout
    (the odometry's catch-up failed so for 30 s); the bus takes the first answer."""
    hub = f"tcp/127.0.0.1:{free_port()}"
    bus = Bus(open_session(build_config(listen=[hub], connect=[])))
    peers = [subprocess.Popen([sys.executable, "-c", ANSWERING_PEER, hub, role], cwd=REPO,
                              stdout=subprocess.PIPE, text=True) for role in ("answers", "holds")]
    try:
        for peer in peers:
            assert peer.stdout.readline().strip() == "ready"
        wait_for(lambda: len(list(bus.session.info.peers_zid())) == 2, timeout=10, what="both peers linked")
        time.sleep(0.5)  # their queryables declared
        for _ in range(3):
            started = time.monotonic()
            assert bus.request("race/answer", None, Clock, timeout=3.0).stamp_ns == 7
            assert time.monotonic() - started < 1.0  # not at the timeout (3 s)
    finally:
        for peer in peers:
            peer.kill()
            peer.wait()
        bus.close()


def test_the_bus_counts_what_it_puts_per_key(bus: Bus):
    """The census's puts (`<service>/stats` `published`), beside what it receives."""
    first, again, other = bus.publisher("census/a"), bus.publisher("census/a"), bus.publisher("census/b")
    for publisher, times in ((first, 2), (again, 1), (other, 4)):
        for stamp in range(times):
            publisher.put(Clock(stamp_ns=stamp + 1))
    assert bus.put_counts() == {"census/a": 3, "census/b": 4}
