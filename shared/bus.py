"""Typed publish/subscribe and request/reply over one Zenoh session.

Rules this layer enforces so that services do not have to remember them:
- payloads are msgspec Structs encoded as msgpack, Zenoh encoding `application/msgpack`;
- a payload that does not decode into the expected type is logged, counted per key and
  skipped; it never raises into Zenoh and never stops a service;
- publishers of data that must not be lost use congestion control BLOCK;
- Zenoh callbacks only decode and hand over (a handler must not block); queries are
  answered on the service's own thread via `QueryEvent.answer()`.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

import msgspec
import zenoh

from shared.messages import ErrorReply, Message

MSGPACK = zenoh.Encoding("application/msgpack")
log = logging.getLogger("wheelmesh.bus")

M = TypeVar("M", bound=Message)
_encoder = msgspec.msgpack.Encoder()


def encode(message: Message) -> bytes:
    return _encoder.encode(message)


class RequestError(RuntimeError):
    """A query got an error reply, no reply, or a reply that does not decode."""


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

    def request(self) -> Any:
        """The decoded request; raises BadRequest."""
        return self.bus.decode_request(self.query, self.request_type)

    def answer(self) -> None:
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
            self.query.reply(self.query.key_expr, encode(message), encoding=MSGPACK)
        finally:
            self.query.drop()  # finalise now so the querier is not left waiting

    def reply_error(self, text: str) -> None:
        try:
            self.query.reply_err(encode(ErrorReply(error=text)), encoding=MSGPACK)
        finally:
            self.query.drop()


class Bus:
    """A service's typed view of its Zenoh session; closes everything it declared."""

    def __init__(self, session: zenoh.Session):
        self.session = session
        self.received: Counter[str] = Counter()
        self.malformed: Counter[str] = Counter()
        self._declared: list[Any] = []
        self._lock = threading.Lock()

    # -- publishing ------------------------------------------------------------------------

    def publisher(self, key: str, *, must_arrive: bool = True) -> TypedPublisher:
        congestion = zenoh.CongestionControl.BLOCK if must_arrive else zenoh.CongestionControl.DROP
        pub = self.session.declare_publisher(key, encoding=MSGPACK, congestion_control=congestion)
        self._declared.append(pub)
        return TypedPublisher(pub)

    # -- subscribing -----------------------------------------------------------------------

    def subscribe(self, key: str, message_type: type[M], handler: Callable[[M], None]) -> None:
        """Call `handler(message)` on Zenoh's thread for each well-formed sample on `key`."""
        decoder = msgspec.msgpack.Decoder(message_type)

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            sample_key = str(sample.key_expr)
            try:
                message = decoder.decode(sample.payload.to_bytes())
            except (msgspec.DecodeError, msgspec.ValidationError) as exc:
                self._count_malformed(sample_key, exc)
                return
            self.received[sample_key] += 1
            handler(message)

        self._declared.append(self.session.declare_subscriber(key, on_sample))

    def subscribe_to(self, key: str, message_type: type[M], inbox: queue.SimpleQueue) -> None:
        """Put each well-formed message on `key` into `inbox` (never blocks)."""
        self.subscribe(key, message_type, inbox.put)

    def subscribe_raw(self, key: str, handler: Callable[[zenoh.Sample], None]) -> None:
        """For recorders: every sample, undecoded. `handler` must not block."""
        self._declared.append(self.session.declare_subscriber(key, handler))

    def _count_malformed(self, key: str, exc: Exception) -> None:
        with self._lock:
            self.malformed[key] += 1
            count = self.malformed[key]
        # Log the first few and then sparsely: a flood of garbage must not flood the log.
        if count <= 5 or count % 1000 == 0:
            log.warning("skipped malformed message #%d on %s: %s", count, key, exc)

    # -- queries ---------------------------------------------------------------------------

    def serve(
        self,
        key: str,
        request_type: type[Message] | None,
        handler: Callable[[Any], Message],
        inbox: queue.SimpleQueue,
    ) -> None:
        """Answer queries on `key` with `handler(request)`, run where `inbox` is drained.

        An empty payload decodes to `request_type()` (all defaults) when that is possible.
        """

        def on_query(query: zenoh.Query) -> None:
            inbox.put(QueryEvent(self, query, request_type, handler))

        self._declared.append(self.session.declare_queryable(key, on_query))

    def decode_request(self, query: zenoh.Query, request_type: type[M] | None) -> M | None:
        if request_type is None:
            return None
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
        """Send one query and return the first reply. Never call this in a Zenoh callback."""
        payload = encode(request) if request is not None else None
        replies = self.session.get(
            key,
            payload=payload,
            encoding=MSGPACK if payload is not None else None,
            timeout=timeout,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )
        for reply in replies:
            if reply.ok is not None:
                try:
                    return msgspec.msgpack.decode(reply.ok.payload.to_bytes(), type=reply_type)
                except (msgspec.DecodeError, msgspec.ValidationError) as exc:
                    raise RequestError(f"{key}: reply is not a {reply_type.__name__}: {exc}") from exc
            raise RequestError(f"{key}: {_error_text(reply.err.payload.to_bytes())}")
        raise RequestError(f"{key}: no reply within {timeout:g} s (is the service running?)")

    # -- lifecycle -------------------------------------------------------------------------

    def watch_tokens(self, key: str, on_change: Callable[[str, bool], None]) -> None:
        """`on_change(token_key, alive)` for every liveliness token on `key`, present ones first."""

        def on_sample(sample: zenoh.Sample) -> None:
            on_change(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        self._declared.append(self.session.liveliness().declare_subscriber(key, on_sample, history=True))

    def declare_token(self, key: str) -> None:
        self._declared.append(self.session.liveliness().declare_token(key))

    def close(self) -> None:
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:  # already gone with a dead link; nothing left to free
                log.debug("undeclare failed", exc_info=True)
        self._declared.clear()
        self.session.close()


class TypedPublisher:
    def __init__(self, publisher: zenoh.Publisher):
        self._publisher = publisher

    def put(self, message: Message) -> None:
        self._publisher.put(_encoder.encode(message))


def _error_text(payload: bytes) -> str:
    try:
        return msgspec.msgpack.decode(payload, type=ErrorReply).error
    except (msgspec.DecodeError, msgspec.ValidationError):
        return payload.decode("utf-8", "replace")
