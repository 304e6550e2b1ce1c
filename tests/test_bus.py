"""The typed bus on one real Zenoh session (its samples delivered locally): what it counts
per key, off every subscription's own thread, and what it drops."""

from __future__ import annotations

import queue

import msgspec
import pytest

from shared.contract.messages import Clock
from shared.mesh.bus import BoundedCounter, Bus
from shared.mesh.session import build_config, free_port, open_session

from conftest import wait_for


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
