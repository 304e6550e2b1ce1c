"""Messaging between two processes (the far end is services/tools/messaging_peer.py):
throughput and one-way latency of the typed bus (shared/mesh/bus.py) against bare
zenoh-python with raw bytes of the same size, and against bare zenoh-python with the
typed bus's msgspec encode and decode (the bus's own cost is typed against raw_decoded);
per message (a joint-state message) and batched (a 30-tick state batch), none lost. And
what receiving costs when every message wakes the receiver (state batches 1 ms apart, as
a closed loop's traffic comes): the receiver's CPU per message, by Zenoh's threads and
Python's, with Zenoh's receiving runtime on one worker thread and on two (Zenoh's
default, which the mesh keeps: docs/results.md says why), alternating."""

from __future__ import annotations

import json
import os
import queue
import statistics
import subprocess
import sys
import time

import msgspec
import zenoh

from services.tools.supervision import REPO
from shared.contract.messages import JointStates, StateBatch
from shared.mesh.bus import Bus
from shared.mesh.session import build_config, free_port, open_session

BATCH_ROWS = 30  # rows of a state batch here (the sim's default holds 60): docs/results.md gives this size
MESSAGE_POOL = 1000  # distinct messages a throughput run sends round
MATCH_TIMEOUT_S = 10.0
PACED_MESSAGES, PACED_PERIOD_S, PACED_PAIRS = 2000, 0.001, 2
KINDS = ("typed", "raw", "raw_decoded")


class Throughput(msgspec.Struct):
    messages: int
    received: int
    lost: int
    messages_per_s: float


class Latency(msgspec.Struct):
    p50_us: float
    p99_us: float
    mean_us: float


class KindFigures(msgspec.Struct):
    throughput: Throughput
    latency: Latency


class PayloadFigures(msgspec.Struct):
    payload_bytes: int
    typed: KindFigures
    raw: KindFigures
    raw_decoded: KindFigures


class PacedCost(msgspec.Struct):
    """The receiver's CPU per message, messages `period_ms` apart (each wakes it)."""

    rx_workers: int
    messages: int
    period_ms: float
    cpu_us_per_message: float
    zenoh_threads_us: float
    python_threads_us: float


class Messaging(msgspec.Struct):
    joint_states: PayloadFigures
    state_batch: PayloadFigures
    paced: list[PacedCost]
    # bench.json's summary keys: the per-message (joint-state) figures
    typed: KindFigures
    raw: KindFigures
    raw_decoded: KindFigures


def _joint_states(i: int) -> JointStates:
    return JointStates(stamp_ns=i * 16_666_667, name=["left_wheel_joint", "right_wheel_joint"],
                       position=[0.001 * i, 0.002 * i], velocity=[3.0, 3.0])


def _state_batch(i: int) -> StateBatch:
    rows = range(i * BATCH_ROWS, (i + 1) * BATCH_ROWS)
    column = [0.001 * r for r in rows]
    return StateBatch(stamp_ns=[r * 16_666_667 for r in rows], tick=list(rows),
                      joints=["left_wheel_joint", "right_wheel_joint"], left_position=column, right_position=column,
                      left_velocity=column, right_velocity=column, x=column, y=column, theta=column, v=column,
                      omega=column, command_left=column, command_right=column, contacts=[[] for _ in rows])


MAKERS = {"joint_states": _joint_states, "state_batch": _state_batch}


def measure(count: int, pings: int) -> Messaging:
    payloads = {}
    for payload, maker in MAKERS.items():
        kinds = {kind: KindFigures(throughput=_throughput(kind, payload, count), latency=_latency(kind, payload, pings))
                 for kind in KINDS}
        payloads[payload] = PayloadFigures(payload_bytes=len(msgspec.msgpack.encode(maker(1))), **kinds)
    per_message = payloads["joint_states"]
    paced = [paced_cost(workers) for _ in range(PACED_PAIRS) for workers in (1, 2)]
    return Messaging(**payloads, paced=paced, typed=per_message.typed, raw=per_message.raw,
                     raw_decoded=per_message.raw_decoded)


class _Peer:
    """messaging_peer.py in a process of its own, connected to our session's endpoint;
    `zenoh_runtime`: its ZENOH_RUNTIME (default: as ours)."""

    def __init__(self, role: str, kind: str, payload: str, endpoint: str, count: int = 0, *,
                 zenoh_runtime: str | None = None):
        env = os.environ | ({"ZENOH_RUNTIME": zenoh_runtime} if zenoh_runtime else {})
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.tools.messaging_peer", role, f"--kind={kind}", f"--payload={payload}",
             f"--endpoint={endpoint}", f"--count={count}"], cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            text=True, env=env)
        if self.proc.stdout.readline().strip() != "ready":
            raise RuntimeError("the messaging peer did not start")
        time.sleep(0.3)  # its subscription routes to us

    def result(self) -> dict:
        out, _ = self.proc.communicate(timeout=120)
        return json.loads(out.strip().splitlines()[-1]) if out.strip() else {}


def _hub() -> tuple[Bus, str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    return Bus(open_session(build_config(listen=[endpoint], hub=True))), endpoint


def _raw_publisher(bus: Bus, key: str):
    return bus.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)


def _until_matched(publisher: zenoh.Publisher, timeout: float = MATCH_TIMEOUT_S) -> None:
    """Wait for the peer's subscription to reach `publisher`: what is sent before finds
    no subscriber (the likely reason a run on a loaded host once lost 774 batches)."""
    deadline = time.monotonic() + timeout
    while not publisher.matching_status.matching:
        if time.monotonic() > deadline:
            raise RuntimeError(f"the messaging peer's subscription did not arrive within {timeout:g} s")
        time.sleep(0.01)


def _throughput(kind: str, payload: str, count: int) -> Throughput:
    bus, endpoint = _hub()
    maker = MAKERS[payload]
    try:
        peer = _Peer("count", kind, payload, endpoint, count)
        # Made before the clock starts, a pool of them sent round (200,000 state batches
        # would take a gigabyte).
        pool = [maker(i) for i in range(min(count, MESSAGE_POOL))]
        if kind == "typed":
            publisher = bus.publisher("bench/ping")
            _until_matched(publisher.entity)
            for i in range(count):
                publisher.put(pool[i % MESSAGE_POOL])
        elif kind == "raw":
            raw, publisher = msgspec.msgpack.encode(maker(1)), _raw_publisher(bus, "bench/ping")
            _until_matched(publisher)
            for _ in range(count):
                publisher.put(raw)
        else:
            encode = msgspec.msgpack.Encoder().encode
            publisher = _raw_publisher(bus, "bench/ping")
            _until_matched(publisher)
            for i in range(count):
                publisher.put(encode(pool[i % MESSAGE_POOL]))
        result = peer.result()
    finally:
        bus.close()
    received = result.get("received", 0)
    span = result.get("first_to_last_s", 0.0)
    return Throughput(messages=count, received=received, lost=count - received,
                      messages_per_s=(received - 1) / span if span > 0 else float("nan"))


def paced_cost(rx_workers: int, count: int = PACED_MESSAGES, period_s: float = PACED_PERIOD_S) -> PacedCost:
    """Typed state batches `period_s` apart to a receiver whose Zenoh receives on
    `rx_workers` threads: its CPU per message, by Zenoh's threads and Python's."""
    bus, endpoint = _hub()
    try:
        peer = _Peer("count", "typed", "state_batch", endpoint, count,
                     zenoh_runtime=f"(rx: (worker_threads: {rx_workers}))")
        publisher = bus.publisher("bench/ping")
        _until_matched(publisher.entity)
        due = time.perf_counter()
        for i in range(count):
            publisher.put(_state_batch(i))
            due += period_s
            time.sleep(max(0.0, due - time.perf_counter()))
        result = peer.result()
    finally:
        bus.close()
    by_thread, received = result.get("cpu_s_by_thread", {}), max(result.get("received", 0), 1)
    python = by_thread.get("python", 0.0)
    zenoh_threads = sum(by_thread.values()) - python
    return PacedCost(rx_workers=rx_workers, messages=received, period_ms=period_s * 1e3,
                     cpu_us_per_message=(python + zenoh_threads) / received * 1e6,
                     zenoh_threads_us=zenoh_threads / received * 1e6, python_threads_us=python / received * 1e6)


def _latency(kind: str, payload: str, pings: int) -> Latency:
    """Round trips through the peer's echo; one-way = round trip / 2."""
    bus, endpoint = _hub()
    maker = MAKERS[payload]
    replies: queue.SimpleQueue = queue.SimpleQueue()
    try:
        peer = _Peer("echo", kind, payload, endpoint)
        if kind == "typed":
            bus.subscribe("bench/pong", type(maker(0)), replies.put)
            ping = bus.publisher("bench/ping")
            send = lambda i: ping.put(maker(i))  # noqa: E731
        elif kind == "raw":
            raw = msgspec.msgpack.encode(maker(1))
            bus.session.declare_subscriber("bench/pong", lambda s: replies.put(s.payload.to_bytes()))
            raw_ping = _raw_publisher(bus, "bench/ping")
            send = lambda _i: raw_ping.put(raw)  # noqa: E731
        else:
            decode, encode = msgspec.msgpack.Decoder(type(maker(0))).decode, msgspec.msgpack.Encoder().encode
            bus.session.declare_subscriber("bench/pong", lambda s: replies.put(decode(s.payload.to_bytes())))
            raw_ping = _raw_publisher(bus, "bench/ping")
            send = lambda i: raw_ping.put(encode(maker(i)))  # noqa: E731
        time.sleep(0.3)
        for i in range(50):  # warm up
            send(i)
            replies.get(timeout=5)
        samples = []
        for i in range(pings):
            start = time.perf_counter()
            send(i)
            replies.get(timeout=5)
            samples.append((time.perf_counter() - start) / 2 * 1e6)
        peer.proc.stdin.close()
        peer.proc.wait(timeout=30)
    finally:
        bus.close()
    samples.sort()
    return Latency(p50_us=samples[len(samples) // 2], p99_us=samples[int(len(samples) * 0.99)],
                   mean_us=statistics.fmean(samples))


def print_messaging(m: Messaging) -> None:
    print("\nmessaging between two processes over loopback TCP (typed bus vs bare zenoh-python)")
    print(f"{'':<30}{'bytes':>7}{'msg/s':>11}{'lost':>6}{'p50 us':>9}{'p99 us':>9}")
    for payload in MAKERS:
        figures: PayloadFigures = getattr(m, payload)
        for kind in KINDS:
            t, lat = getattr(figures, kind).throughput, getattr(figures, kind).latency
            print(f"{payload + ' ' + kind:<30}{figures.payload_bytes:>7}{t.messages_per_s:>11.0f}"
                  f"{t.lost:>6}{lat.p50_us:>9.1f}{lat.p99_us:>9.1f}")
        for against in ("raw", "raw_decoded"):
            other: KindFigures = getattr(figures, against)
            print(f"  {payload}: typed/{against} throughput "
                  f"{figures.typed.throughput.messages_per_s / other.throughput.messages_per_s:.2f}x, "
                  f"latency p50 {figures.typed.latency.p50_us / other.latency.p50_us:.2f}x")
    print("\nreceiving when each message wakes the receiver (typed state batches, alternating runs)")
    for cost in m.paced:
        print(f"  {cost.messages} messages {cost.period_ms:g} ms apart, Zenoh rx on {cost.rx_workers} thread(s): "
              f"{cost.cpu_us_per_message:.0f} us of CPU per message (Zenoh's threads {cost.zenoh_threads_us:.0f}, "
              f"Python's {cost.python_threads_us:.0f})")
