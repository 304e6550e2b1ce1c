"""Typed publish/subscribe and request/reply over one Zenoh session.

Rules this layer enforces so that services do not have to remember them:
- payloads are msgspec Structs encoded as msgpack, Zenoh encoding `application/msgpack`;
- a payload that does not decode into the expected type, or breaks its message's whole
  checks (columns of one length, sizes, order: shared/contract/messages.py), is logged,
  counted per key and skipped; it never raises into Zenoh and never stops a service; one larger than
  MAX_PAYLOAD_BYTES is counted and dropped before it is copied or decoded;
- publishers of data that must not be lost use congestion control BLOCK;
- what a service lost for good (rows a restarted consumer could not catch up on) is
  counted as `missed` in its stats and logged, never silent;
- Zenoh callbacks only decode and hand over (a handler must not block); queries are
  answered on the service's own thread via `QueryEvent.answer()`, and a query is always
  finalised, so no querier is left waiting;
- warnings about bad input are rate-limited; everything declared is undeclared in
  reverse order when the bus closes.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, TypeVar

import msgspec
import zenoh

from shared.contract.messages import ErrorReply, Message
from shared.mesh import reach
from shared.mesh.session import Interrupted, wait_for_links_to_settle

MSGPACK = zenoh.Encoding("application/msgpack")
log = logging.getLogger("wheelmesh.bus")

M = TypeVar("M", bound=Message)
MAX_PAYLOAD_BYTES = 4 * 1024 * 1024  # the largest batch (10,000 rows) is about 1.2 MB
# Every query's replies are delivered as they come. Zenoh's default (consolidation to the
# latest per key) holds them until every route the query took has sent its final; after a
# cut, a peer may send a query both to the hub and to a peer on another host whose interest
# is not yet settled, which never sends its final: the hub's answer, there within a
# millisecond, was then dropped at the timeout, every time, for 30 s (docs/faults.md).
UNCONSOLIDATED = zenoh.ConsolidationMode.NONE
MAX_ATTEMPT_GROWTH = 4  # request_when_answering waits up to 4x its first attempt's timeout for a reply
STOP_POLL_S = 0.05  # wall s between looks at the stop event while a wait is blocked
_encoder = msgspec.msgpack.Encoder()


def encode(message: Message) -> bytes:
    return _encoder.encode(message)


class RequestError(RuntimeError):
    """A query got an error reply, no reply, or a reply that does not decode."""


class NoReply(RequestError):
    """No reply within the query's timeout: nobody answered, or the answer came too late
    (Zenoh then gives an error reply of its own, `Timeout`). Safe to ask again for a
    request that is safe to repeat."""


_NO_MORE_REPLIES = object()


class BadRequest(ValueError):
    """Raised by a query handler: the reply is an error that carries this message."""


@dataclass
class QueryEvent:
    """A query waiting in a service's inbox to be answered on the service's thread.

    `answer()` runs the handler and replies; a service that must wait before it can
    answer keeps the event and calls `reply()` or `reply_error()` later.
    """

    bus: Bus
    query: zenoh.Query
    request_type: type[Message] | None
    handler: Callable[[Any], Message]
    deferred: bool = False  # the handler takes this event and replies when it can
    # The served key when it has no wildcard: a reply on it, not on the query's own key
    # (`wheelmesh/diffbot/*/stats`), passes a router's reply rules, which name each key.
    reply_key: str | None = None

    @property
    def key(self) -> str:
        return str(self.query.key_expr)

    def request(self) -> Any:
        """The decoded request; raises BadRequest."""
        return self.bus.decode_request(self.query, self.request_type)

    def answer(self) -> None:
        if self.deferred:
            self.handler(self)
            return
        try:
            self.reply(self.handler(self.request()))
        except BadRequest as exc:
            log.warning("bad request on %s: %s", self.query.key_expr, exc)
            self.reply_error(str(exc))
        except Exception as exc:  # a bug in a handler must not take the service down
            log.exception("query handler for %s failed", self.query.key_expr)
            self.reply_error(f"internal error: {exc}")

    def reply(self, message: Message) -> None:
        try:
            self.query.reply(self.reply_key or self.query.key_expr, encode(message), encoding=MSGPACK)
        finally:
            self.query.drop()  # finalise now so the querier is not left waiting

    def reply_error(self, text: str) -> None:
        try:
            self.query.reply_err(encode(ErrorReply(error=text)), encoding=MSGPACK)
        finally:
            self.query.drop()


# The per-sample objects are msgspec structs: a frozen dataclass's __init__ measured 0.57 us
# here against 0.11 us, on a path that runs for every sample (each message is ~4 us).
class RawSample(msgspec.Struct, frozen=True):
    """A sample handed over undecoded, for a node that decodes on its own thread."""

    key: str
    payload: bytes


@dataclass(frozen=True)
class Answer:
    """The outcome of `Bus.request_async`, put into the caller's inbox: the reply, or why
    there is none, with the caller's `tag`."""

    tag: Any
    message: Any = None
    error: str | None = None


class Keyed(msgspec.Struct, frozen=True):
    """A decoded message with the key it arrived on (e.g. to name its sender by the key)."""

    key: str
    message: Message


class BoundedCounter(Counter):
    """Counts per key, for at most MAX_COUNTED_KEYS distinct keys: the rest under OTHER_KEYS,
    so that a flood of distinct junk keys cannot grow a service (or its stats reply)."""

    MAX_COUNTED_KEYS = 256
    OTHER_KEYS = "(other keys)"

    def __missing__(self, key: str) -> int:
        return 0

    def add(self, key: str, count: int = 1) -> int:
        """`count` more of `key` (or of OTHER_KEYS, once the keys are full): its total.
        A method rather than `+=` through an overridden __setitem__, which cost twice as
        much on the path of every sample."""
        value = self.get(key)
        if value is None:
            if len(self) >= self.MAX_COUNTED_KEYS:
                key = self.OTHER_KEYS
            value = self.get(key, 0)
        value += count
        dict.__setitem__(self, key, value)
        return value


MIN_WAIT_S = 0.001  # the shortest wait `take` makes (see there)
_PUT = zenoh.SampleKind.PUT


def _fixed_key(key: str) -> str | None:
    """`key` if it names one key (no wildcard: `*`, `**`, `$*`), else None."""
    return None if "*" in key else key


def take(inbox: queue.SimpleQueue, timeout: float) -> Any:
    """`inbox.get(timeout=timeout)` (queue.Empty when nothing comes), around a CPython bug
    that hung the sim: `SimpleQueue.get` with a timeout that finds the queue's lock free
    but nothing queued (a put whose item an earlier get took without the lock) takes the
    lock, recomputes the time left, and waits *forever* when that came out negative
    (Modules/_queuemodule.c, 3.11-3.13: no clamp; a preemption longer than the timeout
    does it, so a 0.7 ms wait on a loaded machine). `get_nowait` first takes a stale free
    lock harmlessly; the wait that follows then starts on a held lock, and is never
    shorter than MIN_WAIT_S. The bug's other way in, a signal near the end of a wait, is
    closed by the signal handlers: they put an event into every node's inbox (node.py)."""
    try:
        return inbox.get_nowait()
    except queue.Empty:
        if timeout <= 0:
            raise
    return inbox.get(timeout=max(timeout, MIN_WAIT_S))


class Bus:
    """A service's typed view of its Zenoh session; closes everything it declared."""

    def __init__(self, session: zenoh.Session, *, stop: threading.Event | None = None):
        """`stop`: set by the process's signal handlers; every wait of the bus ends as
        soon as it is set (raising Interrupted), so a signal is obeyed within
        STOP_POLL_S at every stage."""
        self.session = session
        self.stop = stop or threading.Event()
        self.received = BoundedCounter()  # what nodes decode on their own threads (`decode`)
        # Each subscription counts on its own callback thread, the only one that writes its
        # count: no lock on the path of every sample. `counts()` adds them up.
        self._fixed_key_counts: list[tuple[str, list[int]]] = []
        self._wildcard_counts: list[BoundedCounter] = []
        self._put_counts: list[tuple[str, list[int]]] = []  # per publisher, counted by its `put`
        self.malformed = BoundedCounter()
        self.missed = BoundedCounter()  # inputs lost for good, per kind
        self._declared: list[Any] = []
        self._lock = threading.Lock()

    # -- publishing ------------------------------------------------------------------------

    def publisher(self, key: str, *, must_arrive: bool = True) -> TypedPublisher:
        congestion = zenoh.CongestionControl.BLOCK if must_arrive else zenoh.CongestionControl.DROP
        pub = self.session.declare_publisher(key, encoding=MSGPACK, congestion_control=congestion)
        self._declared.append(pub)
        count = [0]
        self._put_counts.append((key, count))
        return TypedPublisher(pub, count)

    # -- subscribing -----------------------------------------------------------------------

    def subscribe(self, key: str, message_type: type[M], handler: Callable[[M], None]) -> Any:
        """Call `handler(message)` on Zenoh's thread for each well-formed sample on `key`."""
        return self._subscribe_decoded(key, message_type, handler, keyed=False)

    def subscribe_to(self, key: str, message_type: type[M], inbox: queue.SimpleQueue) -> Any:
        """Put each well-formed message on `key` into `inbox` (never blocks)."""
        return self.subscribe(key, message_type, inbox.put)

    def subscribe_keyed(self, key: str, message_type: type[M], inbox: queue.SimpleQueue) -> Any:
        """Put each well-formed message on `key` into `inbox` as `Keyed(key, message)`."""
        put = inbox.put
        return self._subscribe_decoded(key, message_type, lambda sample_key, message: put(Keyed(sample_key, message)),
                                       keyed=True)

    def _subscribe_decoded(self, key: str, message_type: type[M], deliver: Callable, *, keyed: bool) -> Any:
        """`deliver(sample key, message)` (`keyed`), else `deliver(message)`, on Zenoh's
        thread for each well-formed sample. This runs for every sample the node gets:
        nothing in it that is not needed (each call and object costs ~0.1-0.5 us, a small
        message ~4 us in all)."""
        decoder = msgspec.msgpack.Decoder(message_type)
        fixed_key = _fixed_key(key)
        take_sample, checked = self._take_sample, self._checked
        if fixed_key is not None:
            cell = [0]
            self._fixed_key_counts.append((fixed_key, cell))

            def count(_key: str) -> None:
                cell[0] += 1
        else:
            counter = BoundedCounter()
            self._wildcard_counts.append(counter)
            count = counter.add

        if keyed:
            def on_sample(sample: zenoh.Sample) -> None:
                if (taken := take_sample(sample, fixed_key)) is not None:
                    count(taken[0])
                    if (message := checked(*taken, decoder)) is not None:
                        deliver(taken[0], message)
        else:
            def on_sample(sample: zenoh.Sample) -> None:
                if (taken := take_sample(sample, fixed_key)) is not None:
                    count(taken[0])
                    if (message := checked(*taken, decoder)) is not None:
                        deliver(message)

        return self._declare(self.session.declare_subscriber(key, on_sample))

    def subscribe_raw(self, key: str, inbox: queue.SimpleQueue) -> None:
        """Put every sample on `key` into `inbox` undecoded, as a `RawSample`; the node
        decodes it on its own thread with `decode`, which counts it."""

        fixed_key = _fixed_key(key)

        def on_sample(sample: zenoh.Sample) -> None:
            if (taken := self._take_sample(sample, fixed_key)) is not None:
                inbox.put(RawSample(*taken))

        self._declared.append(self.session.declare_subscriber(key, on_sample))

    def put_counts(self) -> dict[str, int]:
        """What this process has published, per key (the delivery census: docs/results.md)."""
        found: dict[str, int] = {}
        for key, cell in list(self._put_counts):
            found[key] = found.get(key, 0) + cell[0]
        return found

    def counts(self) -> tuple[dict[str, int], dict[str, int], dict[str, int]]:
        """Copies of (received, malformed, missed), taken whole (another thread may count meanwhile)."""
        received = BoundedCounter()
        with self._lock:
            decoded_here, malformed, missed = dict(self.received), dict(self.malformed), dict(self.missed)
        # (a dict copy is one step under the GIL: the callback threads may count meanwhile)
        pairs = [(key, cell[0]) for key, cell in self._fixed_key_counts]
        for counts in [decoded_here, *map(dict, self._wildcard_counts)]:
            pairs += counts.items()
        for key, count in pairs:
            if count:
                received.add(key, count)
        return dict(received), malformed, missed

    def count_missed(self, what: str, count: int) -> None:
        """`count` more inputs of kind `what` lost for good (counted in stats, logged)."""
        with self._lock:
            total = self.missed.add(what, count)
        log.warning("%d lost for good on %s (%d so far)", count, what, total)

    def _take_sample(self, sample: zenoh.Sample, fixed_key: str | None = None) -> tuple[str, bytes] | None:
        """A PUT sample's key and bytes, None for a delete or an oversized one (counted);
        `fixed_key`: the subscription's key when it has no wildcard (every sample's key is
        then that one). Each of a zenoh-python sample's attributes is a call into Rust that
        builds a new object, so each is read once, and none that is not needed (the payload
        was read twice: typed throughput of small messages measured 0.41x that of bare
        zenoh-python with the same decode)."""
        payload = sample.payload.to_bytes()  # (Zenoh holds the sample whole already: a copy, then the check)
        if not payload and sample.kind != _PUT:  # a delete (its payload is empty: no need to ask every sample)
            return None
        if len(payload) > MAX_PAYLOAD_BYTES:
            self.count_malformed(f"{sample.key_expr} (oversized)",
                                 f"{len(payload)} bytes, at most {MAX_PAYLOAD_BYTES}: dropped")
            return None
        return fixed_key or str(sample.key_expr), payload

    def decode(self, sample: RawSample, decoder: msgspec.msgpack.Decoder | None) -> Any:
        """Count the sample as received and decode it (None: count only); a malformed
        one is counted and logged, and gives None."""
        with self._lock:
            self.received.add(sample.key)
        return None if decoder is None else self._checked(sample.key, sample.payload, decoder)

    def _checked(self, key: str, payload: bytes, decoder: msgspec.msgpack.Decoder) -> Any:
        """The message of `payload`, checked whole; None for a malformed one (counted)."""
        try:
            message = decoder.decode(payload)  # checked whole: see Message
        except (msgspec.DecodeError, msgspec.ValidationError) as exc:
            self.count_malformed(key, exc)
            return None
        if (problem := message.stream_problem()) is not None:
            self.count_malformed(key, problem)
            return None
        return message

    def count_malformed(self, what: str, exc: Exception | str) -> None:
        """One more bad input of kind `what` (a key, or a key and the reason)."""
        with self._lock:
            count = self.malformed.add(what)
        # Log the first few and then sparsely: a flood of garbage must not flood the log.
        if count <= 5 or count % 1000 == 0:
            log.warning("skipped malformed message #%d on %s: %s", count, what, exc)

    # -- queries ---------------------------------------------------------------------------

    def serve(
        self,
        key: str,
        request_type: type[Message] | None,
        handler: Callable[[Any], Message],
        inbox: queue.SimpleQueue,
        *,
        deferred: bool = False,
    ) -> None:
        """Answer queries on `key` with `handler(request)`, run where `inbox` is drained;
        `deferred`: `handler(event)` gets the QueryEvent and replies when it can.

        An empty payload decodes to `request_type()` (all defaults) when that is possible.
        """

        reply_key = None if "*" in key or "$" in key else key

        def on_query(query: zenoh.Query) -> None:
            inbox.put(QueryEvent(self, query, request_type, handler, deferred, reply_key))

        self._declared.append(self.session.declare_queryable(key, on_query))

    def decode_request(self, query: zenoh.Query, request_type: type[M] | None) -> M | None:
        if request_type is None:
            return None
        if query.payload is not None and len(query.payload) > MAX_PAYLOAD_BYTES:
            raise BadRequest(f"request of {len(query.payload)} bytes; at most {MAX_PAYLOAD_BYTES}")
        payload = query.payload.to_bytes() if query.payload is not None else b""
        if not payload:
            try:
                return request_type()
            except TypeError as exc:
                raise BadRequest(f"empty request: a {request_type.__name__} is required") from exc
        try:
            return msgspec.msgpack.decode(payload, type=request_type)
        except (msgspec.DecodeError, msgspec.ValidationError) as exc:
            raise BadRequest(f"malformed {request_type.__name__}: {exc}") from exc

    def request(
        self,
        key: str,
        request: Message | None,
        reply_type: type[M],
        *,
        timeout: float = 5.0,
    ) -> M:
        """Send one query and return the first reply (RequestError if none, or an error;
        Interrupted if `stop` is set meanwhile). Never call this in a Zenoh callback."""
        error: RequestError | None = None
        for reply in self._replies(key, request, timeout):
            if reply.ok is not None:
                try:
                    return msgspec.msgpack.decode(reply.ok.payload.to_bytes(), type=reply_type)
                except (msgspec.DecodeError, msgspec.ValidationError) as exc:
                    raise RequestError(f"{key}: reply is not a {reply_type.__name__}: {exc}") from exc
            # An error may come from one of several queryables, or from a route that gave
            # up, while another answers: the first answer wins, the first error is kept.
            if error is None:
                error = NoReply(_late_text(key, timeout)) if _is_late(reply.err) else RequestError(
                    f"{key}: {_error_text(reply.err.payload.to_bytes())}")
        raise error if error is not None else NoReply(_no_reply_text(key, timeout))

    def request_all(self, key: str, request: Message | None, reply_type: type[M], *,
                    timeout: float = 2.0) -> list[M]:
        """Every well-formed reply of every queryable on `key` (all of them asked, none
        consolidated away), once they have all answered or `timeout` passed; error replies
        and malformed ones are left out. Interrupted if `stop` is set meanwhile."""
        found = []
        for reply in self._replies(key, request, timeout, target=zenoh.QueryTarget.ALL):
            if reply.ok is not None:
                try:
                    found.append(msgspec.msgpack.decode(reply.ok.payload.to_bytes(), type=reply_type))
                except (msgspec.DecodeError, msgspec.ValidationError) as exc:
                    log.warning("%s: a reply is not a %s: %s", key, reply_type.__name__, exc)
        return found

    def _replies(self, key: str, request: Message | None, timeout: float, **options: Any) -> Iterator[zenoh.Reply]:
        """The replies to one query as they come, until the last (or `timeout`).

        They come through a queue the calling thread waits on, a little at a time, so that
        a stop request interrupts the wait (Interrupted): a plain Zenoh reply channel
        blocks signal handlers until the query's timeout. Each reply comes as it arrives
        (UNCONSOLIDATED)."""
        payload = encode(request) if request is not None else None
        replies: queue.SimpleQueue = queue.SimpleQueue()
        self.session.get(key, zenoh.handlers.Callback(replies.put, lambda: replies.put(_NO_MORE_REPLIES)),
                         payload=payload, encoding=MSGPACK if payload is not None else None, timeout=timeout,
                         congestion_control=zenoh.CongestionControl.BLOCK, **{"consolidation": UNCONSOLIDATED,
                                                                              **options})
        while True:
            try:
                reply = take(replies, STOP_POLL_S)
            except queue.Empty:
                if self.stop.is_set():
                    raise Interrupted(f"{key}: stopped while waiting for a reply") from None
                continue
            if reply is _NO_MORE_REPLIES:
                return
            yield reply

    def request_async(self, key: str, request: Message | None, reply_type: type[M], inbox: queue.SimpleQueue,
                      tag: Any, *, timeout: float = 5.0) -> None:
        """Send one query without waiting: one `Answer(tag, ...)` goes into `inbox`, with
        the first reply, or the error (an error reply, no reply within `timeout`)."""
        answered = threading.Event()
        errors: list[str] = []  # the first error reply, told only if no answer comes (see `request`)

        def on_reply(reply: zenoh.Reply) -> None:
            if answered.is_set():
                return
            if reply.ok is None:
                if not errors:
                    errors.append(_late_text(key, timeout) if _is_late(reply.err) else
                                  f"{key}: {_error_text(reply.err.payload.to_bytes())}")
                return
            answered.set()
            try:
                inbox.put(Answer(tag, message=msgspec.msgpack.decode(reply.ok.payload.to_bytes(), type=reply_type)))
            except (msgspec.DecodeError, msgspec.ValidationError) as exc:
                inbox.put(Answer(tag, error=f"{key}: reply is not a {reply_type.__name__}: {exc}"))

        def on_done() -> None:
            if not answered.is_set():
                inbox.put(Answer(tag, error=errors[0] if errors else _no_reply_text(key, timeout)))

        payload = encode(request) if request is not None else None
        self.session.get(key, zenoh.handlers.Callback(on_reply, on_done), payload=payload,
                         encoding=MSGPACK if payload is not None else None, timeout=timeout,
                         congestion_control=zenoh.CongestionControl.BLOCK, consolidation=UNCONSOLIDATED)

    def request_when_answering(
        self, key: str, request: Message | None, reply_type: type[M], *, timeout: float,
        alive: Callable[[], None] = lambda: None, attempt_timeout: float = 2.0,
    ) -> M:
        """`request()`, asked again while nobody answers in time (a service still starting
        has no queryable yet; a loaded one answers after the attempt's timeout), so only for
        a request that is safe to repeat; the first attempt waits `attempt_timeout` for its
        reply, each next one twice as long as the last, up to 4x. An error reply raises at
        once; `alive()` may raise to give up early (e.g. a service process that died);
        NoReply after `timeout` wall seconds without an answer, Interrupted when `stop` is
        set."""
        deadline = time.monotonic() + timeout
        attempt = attempt_timeout
        while True:
            alive()
            try:
                left = max(deadline - time.monotonic(), 0.1)
                return self.request(key, request, reply_type, timeout=min(attempt, left))
            except NoReply:
                # No answer while this host cannot reach some peers: say so now, not at the deadline.
                if time.monotonic() > deadline or reach.hint():
                    raise
                # A slow answer (a loaded service, a long link) is waited for longer each
                # time rather than asked for again and again, which loads it more.
                attempt = min(attempt * 2, attempt_timeout * MAX_ATTEMPT_GROWTH)
            if self.stop.wait(0.1):
                raise Interrupted(f"{key}: stopped while waiting for the service to answer")

    # -- lifecycle -------------------------------------------------------------------------

    def settle(self, *, first_link_timeout: float = 0.0) -> None:
        """Wait for our links to settle before declaring what others wait for (see
        `wait_for_links_to_settle`); Interrupted when `stop` is set meanwhile."""
        if not wait_for_links_to_settle(self.session, first_link_timeout=first_link_timeout, stop=self.stop):
            raise Interrupted("stopped while waiting for links")

    def watch_tokens(self, key: str, on_change: Callable[[str, bool], None]) -> None:
        """`on_change(token_key, alive)` for every liveliness token on `key`, present ones first."""

        def on_sample(sample: zenoh.Sample) -> None:
            on_change(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        self._declared.append(self.session.liveliness().declare_subscriber(key, on_sample, history=True))

    def tokens(self, key: str, *, timeout: float = 1.0) -> list[str]:
        """The keys of the liveliness tokens alive on `key` now."""
        replies: queue.SimpleQueue = queue.SimpleQueue()
        self.session.liveliness().get(key, zenoh.handlers.Callback(replies.put, lambda: replies.put(_NO_MORE_REPLIES)),
                                      timeout=timeout)
        found = []
        while (reply := replies.get()) is not _NO_MORE_REPLIES:
            if reply.ok is not None:
                found.append(str(reply.ok.key_expr))
        return found

    def declare_token(self, key: str) -> Any:
        return self._declare(self.session.liveliness().declare_token(key))

    def _declare(self, entity: Any) -> Any:
        self._declared.append(entity)
        return entity

    def undeclare(self, entity: Any) -> None:
        """Undeclare one entity before the bus closes (e.g. a temporary token or publisher)."""
        if isinstance(entity, TypedPublisher):
            entity = entity.entity
        self._declared.remove(entity)
        entity.undeclare()

    def close(self) -> None:
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:  # already gone with a dead link; nothing left to free
                log.debug("undeclare failed", exc_info=True)
        self._declared.clear()
        reach.stop_watching(self.session)
        self.session.close()


class TypedPublisher:
    def __init__(self, publisher: zenoh.Publisher, count: list[int]):
        self._publisher = publisher
        self._count = count  # puts so far: written here only (a publisher is used by one thread)
        self.entity = publisher  # what `Bus.undeclare` undeclares

    def put(self, message: Message) -> bytes:
        """Publish `message`; the payload as sent (for a publisher that keeps what it sent)."""
        payload = _encoder.encode(message)
        self._publisher.put(payload)
        self._count[0] += 1
        return payload


def _is_late(error: zenoh.ReplyError) -> bool:
    """Zenoh's own error reply for a query whose timeout passed before its queryable
    answered (ours are msgpack ErrorReply)."""
    return error.encoding != MSGPACK and error.payload.to_bytes() == b"Timeout"


def _no_reply_text(key: str, timeout: float) -> str:
    return f"{key}: no reply within {round(timeout, 1):g} s (is the service running?{reach.hint()})"


def _late_text(key: str, timeout: float) -> str:
    return f"{key}: no reply within {round(timeout, 1):g} s (the service did not answer in time{reach.hint()})"


def _error_text(payload: bytes) -> str:
    try:
        return msgspec.msgpack.decode(payload, type=ErrorReply).error
    except (msgspec.DecodeError, msgspec.ValidationError):
        return payload.decode("utf-8", "replace")
