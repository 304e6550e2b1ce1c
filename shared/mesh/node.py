"""What every service process does around its own work: logging, signals, one session,
and one service loop.

`ServiceContext` opens the session after argument parsing (never before a fork), turns
SIGINT and SIGTERM into a `stop` event, and on the way out undeclares everything and
closes the session, so no process hangs at exit.

`Node` is the base of every mesh node: it owns the node's inbox (Zenoh callbacks only
put decoded messages and queries there), dispatches each event by its type on the node's
own thread, answers `<service>/stats`, and offers the waits a node needs (pending events
only, until a wall-clock deadline, until a condition holds). A node takes a bus, keys and
a stop event, so tests can drive it tick by tick with a fake bus instead of Zenoh.
"""

from __future__ import annotations

import argparse
import logging
import os
import queue
import signal
import threading
import time
import weakref
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import Any

from shared.contract.keys import DEFAULT_ROBOT, Keys
from shared.contract.messages import Message, ServiceStats
from shared.mesh.bus import Bus, Keyed, QueryEvent, take
from shared.mesh.read_queries import ReadQueries
from shared.mesh.session import Interrupted, ZenohConfigError, add_zenoh_arguments, config_from_args, open_session
from shared.mesh.supervisor_watch import stop_when_the_supervisor_goes

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
FIRST_LINK_TIMEOUT_S = 30.0  # a service started before its hub waits this long for it


class ConfigError(ValueError):
    """An invalid flag or setting: reported as one line, exit status 2."""


class ServiceFailed(RuntimeError):
    """A service a command runs failed; the message says why in its own words: reported
    as one line, exit status 1 (services/tools/supervision.py raises it)."""


def setup_logging(level: str | None = None) -> None:
    level = (level or os.environ.get("WHEELMESH_LOG", "INFO")).upper()
    logging.basicConfig(level=level, format=LOG_FORMAT)


def add_service_arguments(parser: argparse.ArgumentParser, *, zenoh_mode_flag: bool = True) -> None:
    parser.add_argument("--robot", default=DEFAULT_ROBOT, help="robot name, the key prefix wheelmesh/<robot>/")
    parser.add_argument("--log-level", default=None, help="DEBUG, INFO, WARNING (default: $WHEELMESH_LOG or INFO)")
    add_zenoh_arguments(parser, mode_flag=zenoh_mode_flag)


class ServiceContext:
    """`with ServiceContext(args, "odometry") as ctx:` -> ctx.bus, ctx.keys, ctx.stop."""

    def __init__(self, args: argparse.Namespace, name: str, *, hub: bool = False):
        self.name = name
        self.log = logging.getLogger(f"wheelmesh.{name}")
        try:
            self.keys = Keys(args.robot)
        except ValueError as exc:
            raise ConfigError(str(exc)) from exc
        self._config = config_from_args(args, hub=hub, role=name)
        self._hub = hub
        self.stop = threading.Event()
        self.bus: Bus | None = None

    def __enter__(self) -> ServiceContext:
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, self._on_signal)
        stop_when_the_supervisor_goes(self.stop)
        self.log.info("opening the Zenoh session")
        self.bus = Bus(open_session(self._config, stop=self.stop), stop=self.stop)
        try:
            # Let gossip link us to the peers already there before we declare anything,
            # so that being ready (answering queries) means receiving everything.
            self.bus.settle(first_link_timeout=0.0 if self._hub else FIRST_LINK_TIMEOUT_S)
        except Interrupted:
            self.__exit__()
            raise
        self.log.info("session %s open", self.bus.session.info.zid())
        return self

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        self.stop.set()
        # A wait on an inbox that the signal interrupted can wait forever in CPython (see
        # `take`): an event in every inbox ends it (SimpleQueue.put is safe in a handler).
        for inbox in list(_INBOXES):
            inbox.put(WAKE_UP)
        self.log.info("%s received, shutting down", signal.Signals(signum).name)

    def __exit__(self, *_exc: object) -> None:
        if self.bus is not None:
            bus, self.bus = self.bus, None
            if bus.malformed:
                self.log.warning("malformed messages skipped: %s", dict(bus.malformed))
            bus.close()
            self.log.info("session closed")


class _WakeUp:
    """Put into every node's inbox on SIGINT and SIGTERM, so that its wait ends at once."""


WAKE_UP = _WakeUp()
_INBOXES: weakref.WeakSet = weakref.WeakSet()  # every node's inbox in this process


class Node:
    """One inbox, events dispatched by type on the node's thread; see the module docstring."""

    POLL_S = 0.1  # wall s the loop waits for an event before it checks `stop` again

    def __init__(self, name: str, bus: Bus, keys: Keys, stop: threading.Event):
        self.name = name
        self.bus = bus
        self.keys = keys
        self.stop = stop
        self.log = logging.getLogger(f"wheelmesh.{name}")
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        _INBOXES.add(self.inbox)
        self._handlers: dict[type, Callable[[Any], None]] = {_WakeUp: lambda _event: None}
        self._keyed_handlers: dict[type, Callable[[str, Any], None]] = {}
        self.reads = ReadQueries(name, bus, stop)  # read-only queries, off this thread once it runs

    # -- wiring ------------------------------------------------------------------------------

    def subscribe(self, key: str, message_type: type[Message], handler: Callable[[Any], None]) -> None:
        """`handler(message)` on the node's thread for each well-formed message on `key`.
        Messages are dispatched by type: two keys of one type with different handlers
        need `subscribe_keyed` (a second handler would silently take the first's messages)."""
        if self._handlers.get(message_type, handler) != handler:
            raise ValueError(f"{message_type.__name__} already has a handler on this node: subscribe_keyed tells "
                             f"{key} apart")
        self.on(message_type, handler)
        self.bus.subscribe_to(key, message_type, self.inbox)

    def subscribe_keyed(self, key: str, message_type: type[Message], handler: Callable[[str, Any], None]) -> None:
        """`handler(key, message)` on the node's thread for each well-formed message on `key`."""
        if self._keyed_handlers.get(message_type, handler) != handler:
            raise ValueError(f"{message_type.__name__} already has a keyed handler on this node: give each key's "
                             "messages to one handler that tells the keys apart")
        self._keyed_handlers[message_type] = handler
        self.bus.subscribe_keyed(key, message_type, self.inbox)

    def serve(self, key: str, request_type: type[Message] | None, handler: Callable[[Any], Message], *,
              deferred: bool = False) -> None:
        """Answer queries on `key` on the node's thread (see `Bus.serve`)."""
        self.bus.serve(key, request_type, handler, self.inbox, deferred=deferred)

    def serve_read(self, key: str, request_type: type[Message] | None, handler: Callable[[Any], Message], *,
                   rows: Callable[[Message], int] | None = None, estimate: Callable[[Any], int] | None = None) -> None:
        """Answer a read-only query off the node's thread, at a bounded cost (see
        shared/mesh/read_queries.py); `handler` must read the node's state whole."""
        self.reads.serve(key, request_type, handler, rows=rows, estimate=estimate)

    def on(self, event_type: type, handler: Callable[[Any], None]) -> None:
        """`handler(event)` for events of exactly `event_type` put into the inbox."""
        self._handlers[event_type] = handler

    def serve_stats(self) -> None:
        """Answer `<service>/stats`. Launchers and tests take an answer as "ready", so a
        node declares this after its subscriptions and queryables."""
        self.serve_read(self.keys.stats(self.name), None, self._stats)

    def _stats(self, _request: None) -> ServiceStats:
        received, malformed, missed = self.bus.counts()
        return ServiceStats(service=self.name, received=received, malformed=malformed, missed=missed,
                            published=self.bus.put_counts())

    # -- the loop ----------------------------------------------------------------------------

    def run(self) -> None:
        """Handle events until `stop`, calling `after_event()` after each wait; a wait
        the stop interrupted (a pending request) ends the loop the same way."""
        self.reads.start()
        try:
            while not self.stop.is_set():
                self.handle_next(self.next_wait_s())
                self.after_event()
        except Interrupted as exc:
            self.log.info("%s", exc)
        self.on_stop()
        self.reads.join()  # a reply under way ends before the session closes under it

    def next_wait_s(self) -> float:
        """Wall seconds the loop waits for an event before `after_event()` runs anyway: a
        node with work due sooner (a timed window) says so."""
        return self.POLL_S

    def after_event(self) -> None:
        """Work that follows events (a pending tick, deferred replies); none by default."""

    def on_stop(self) -> None:
        """Last work before the session closes; none by default."""

    def dispatch(self, event: object) -> None:
        handler = self._handlers.get(type(event))
        if handler is not None:
            handler(event)
        elif isinstance(event, Keyed) and type(event.message) in self._keyed_handlers:
            self._keyed_handlers[type(event.message)](event.key, event.message)
        elif isinstance(event, QueryEvent):
            event.answer()
        else:
            self.log.warning("no handler for %s: dropped", type(event).__name__)

    def handle_next(self, timeout: float) -> bool:
        """Handle one event if one arrives within `timeout` wall seconds."""
        self.reads.answer_pending()
        try:
            event = take(self.inbox, timeout)
        except queue.Empty:
            return False
        self.dispatch(event)
        return True

    def handle_pending(self) -> None:
        """Handle every event already in the inbox, without waiting. (The sim's stepping
        thread calls this every tick: an empty inbox costs no exception.)"""
        while True:
            self.reads.answer_pending()
            if self.inbox.empty():  # this thread alone takes from it: not empty stays so
                return
            self.dispatch(self.inbox.get_nowait())

    def handle_until(self, deadline: float) -> None:
        """Handle events until the wall clock reaches `deadline` (time.monotonic())."""
        while not self.stop.is_set():
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self.handle_pending()
                return
            self.handle_next(min(remaining, self.POLL_S))


def node_main(prog: str, add_arguments: Callable[[argparse.ArgumentParser], None],
              run: Callable[[argparse.Namespace], int], *, zenoh_mode_flag: bool = True,
              argv: list[str] | None = None) -> int:
    """The `main()` of a node program of your own (examples/): the flags every service
    takes (`--robot`, `--connect`, `--secure`, ...) beside its own, logging, and a bad flag
    or setting (a `ConfigError` from `run`) as one line with exit status 2, as
    `wheelmesh <command>` does. `zenoh_mode_flag=False` leaves `--mode` to the node."""
    parser = argparse.ArgumentParser(prog=prog)
    add_service_arguments(parser, zenoh_mode_flag=zenoh_mode_flag)
    add_arguments(parser)
    args = parser.parse_args(argv)
    setup_logging(args.log_level)
    try:
        return run(args)
    except (ConfigError, ZenohConfigError) as exc:
        parser.exit(2, f"{prog}: error: {exc}\n")
    except Interrupted as exc:  # stopped before it was up
        logging.getLogger(f"wheelmesh.{prog}").info("%s", exc)
        return 0


def free_segment(path: Path) -> Path:
    """`path` if it does not exist, else the first free `<stem>.<n><suffix>`: a restarted
    recorder continues in a new segment and never truncates what an earlier one wrote."""
    candidate, n = path, 0
    while candidate.exists():
        n += 1
        candidate = path.with_name(f"{path.stem}.{n}{path.suffix}")
    return candidate
