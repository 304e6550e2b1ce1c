"""A fake bus for in-process tests of one node's logic, beside (not instead of) the
integration tests that run real processes over Zenoh.

`FakeBus` is the real `Bus` (its decoding, counting and query finalising) with the
session replaced by synchronous in-process delivery: every put is encoded and decoded
as on the wire and reaches each matching subscriber at once; queries become the same
`QueryEvent`s a node's inbox gets from Zenoh; what the node itself asks other services
is answered by responders the test registers. Nothing here opens a socket.
"""

from __future__ import annotations

import queue
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgspec
import zenoh

from shared.contract.messages import ErrorReply, Message
from shared.mesh.bus import Answer, Bus, QueryEvent, RawSample, RequestError, encode


class FakePublisher:
    def __init__(self, bus: FakeBus, key: str):
        self._bus, self._key = bus, key

    def put(self, message: Message) -> bytes:
        self._bus.put(self._key, message)
        return encode(message)


@dataclass
class _Payload:
    data: bytes

    def to_bytes(self) -> bytes:
        return self.data

    def __len__(self) -> int:
        return len(self.data)


@dataclass
class FakeQuery:
    """Stands for a `zenoh.Query`; keeps what the node replied."""

    key_expr: str
    payload: _Payload | None
    replies: list[bytes] = field(default_factory=list)
    errors: list[bytes] = field(default_factory=list)
    dropped: bool = False

    def reply(self, _key_expr: str, payload: bytes, encoding: Any = None) -> None:
        self.replies.append(payload)

    def reply_err(self, payload: bytes, encoding: Any = None) -> None:
        self.errors.append(payload)

    def drop(self) -> None:
        self.dropped = True

    def answer(self, reply_type: type[Message]) -> Message:
        """The one reply, decoded; AssertionError if the node replied an error or nothing."""
        assert self.dropped and not self.errors, [msgspec.msgpack.decode(e, type=ErrorReply) for e in self.errors]
        (payload,) = self.replies
        return msgspec.msgpack.decode(payload, type=reply_type)

    @property
    def error(self) -> str:
        assert self.dropped and not self.replies
        (payload,) = self.errors
        return msgspec.msgpack.decode(payload, type=ErrorReply).error


class FakeBus(Bus):
    def __init__(self) -> None:
        super().__init__(session=None)
        self._subscribers: list[tuple[zenoh.KeyExpr, Callable[[str, bytes], None]]] = []
        self._queryables: dict[str, Callable[[FakeQuery], None]] = {}
        self._token_watchers: list[tuple[zenoh.KeyExpr, Callable[[str, bool], None]]] = []
        self.declared_tokens: set[str] = set()  # this process's own, and those of others (set_token)
        self.published: dict[str, list[Message]] = defaultdict(list)  # every put, by key
        self.responders: dict[str, Callable[[Message | None], Message]] = {}
        self.requests: dict[str, list[Message | None]] = defaultdict(list)  # what the node asked

    # -- what a node declares ----------------------------------------------------------------

    def publisher(self, key: str, *, must_arrive: bool = True) -> FakePublisher:
        return FakePublisher(self, key)

    def _subscribe_decoded(self, key: str, message_type: type[Message], deliver: Callable, *, keyed: bool) -> Any:
        decoder = msgspec.msgpack.Decoder(message_type)

        def on_put(sample_key: str, payload: bytes) -> None:
            message = self.decode(RawSample(sample_key, payload), decoder)
            if message is not None and keyed:
                deliver(sample_key, message)
            elif message is not None:
                deliver(message)

        self._subscribers.append((zenoh.KeyExpr(key), on_put))
        return on_put

    def subscribe_raw(self, key: str, inbox: queue.SimpleQueue) -> None:
        self._subscribers.append((zenoh.KeyExpr(key), lambda k, payload: inbox.put(RawSample(k, payload))))

    def serve(self, key: str, request_type: type[Message] | None, handler: Callable[[Any], Message],
              inbox: queue.SimpleQueue, *, deferred: bool = False) -> None:
        self._queryables[key] = lambda query: inbox.put(QueryEvent(self, query, request_type, handler, deferred))

    def watch_tokens(self, key: str, on_change: Callable[[str, bool], None]) -> None:
        self._token_watchers.append((zenoh.KeyExpr(key), on_change))

    def declare_token(self, key: str) -> str:
        self.declared_tokens.add(key)
        return key

    def undeclare(self, entity: Any) -> None:
        self.declared_tokens.discard(entity)

    def settle(self, *, first_link_timeout: float = 0.0) -> None:
        """No links to settle in one process."""

    def close(self) -> None:
        self._subscribers.clear()
        self._queryables.clear()

    # -- what the node asks others ----------------------------------------------------------

    def request(self, key: str, request: Message | None, reply_type: type[Message], *, timeout: float = 5.0):
        self.requests[key].append(request)
        responder = self.responders.get(key)
        if responder is None:
            raise RequestError(f"{key}: no reply within {timeout:g} s (is the service running?)")
        return msgspec.msgpack.decode(encode(responder(request)), type=reply_type)

    def request_all(self, key: str, request: Message | None, reply_type: type[Message], *,
                    timeout: float = 2.0) -> list:
        """The registered responder's reply, as the one queryable's; none without a responder."""
        try:
            return [self.request(key, request, reply_type, timeout=timeout)]
        except RequestError:
            return []

    def request_async(self, key: str, request: Message | None, reply_type: type[Message], inbox: queue.SimpleQueue,
                      tag: Any, *, timeout: float = 5.0) -> None:
        try:
            inbox.put(Answer(tag, message=self.request(key, request, reply_type, timeout=timeout)))
        except RequestError as exc:
            inbox.put(Answer(tag, error=str(exc)))

    # -- what the test does -----------------------------------------------------------------

    def put(self, key: str, message: Message) -> None:
        """Publish on `key` (as the node under test, or as another service)."""
        self.published[key].append(message)
        self.put_bytes(key, encode(message))

    def put_bytes(self, key: str, payload: bytes) -> None:
        target = zenoh.KeyExpr(key)
        for key_expr, deliver in list(self._subscribers):
            if key_expr.intersects(target):
                deliver(key, payload)

    def query(self, key: str, request: Message | None = None) -> FakeQuery:
        """Put a query into the inbox of the node that serves `key`; the node answers it
        when it handles its inbox."""
        query = FakeQuery(key, None if request is None else _Payload(encode(request)))
        self._queryables[key](query)
        return query

    def tokens(self, key: str, *, timeout: float = 1.0) -> list[str]:
        target = zenoh.KeyExpr(key)
        return sorted(token for token in self.declared_tokens if zenoh.KeyExpr(token).intersects(target))

    def set_token(self, key: str, alive: bool) -> None:
        """A liveliness token of another process appears or vanishes."""
        (self.declared_tokens.add if alive else self.declared_tokens.discard)(key)
        target = zenoh.KeyExpr(key)
        for key_expr, on_change in self._token_watchers:
            if key_expr.intersects(target):
                on_change(key, alive)

    def last(self, key: str) -> Message:
        return self.published[key][-1]
