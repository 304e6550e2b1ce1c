"""What every service process does around its own work: logging, signals, one session.

`ServiceContext` opens the session after argument parsing (never before a fork),
turns SIGINT and SIGTERM into a `stop` event, and on the way out undeclares
everything and closes the session, so no process hangs at exit.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import threading
from types import FrameType

from shared.bus import Bus
from shared.keys import DEFAULT_ROBOT, Keys
from shared.messages import ServiceStats
from shared.zenoh_session import add_zenoh_arguments, config_from_args, open_session, wait_for_links_to_settle

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
FIRST_LINK_TIMEOUT_S = 30.0  # a service started before its hub waits this long for it


class ConfigError(ValueError):
    """An invalid flag or setting: reported as one line, exit status 2."""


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
        self._config = config_from_args(args, hub=hub)
        self._hub = hub
        self.stop = threading.Event()
        self.bus: Bus | None = None

    def __enter__(self) -> ServiceContext:
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, self._on_signal)
        self.bus = Bus(open_session(self._config))
        # Let gossip link us to the peers already there before we declare anything, so
        # that being ready (answering queries) means receiving everything.
        wait_for_links_to_settle(self.bus.session, first_link_timeout=0.0 if self._hub else FIRST_LINK_TIMEOUT_S)
        self.log.info("session %s open", self.bus.session.info.zid())
        return self

    def serve_stats(self, inbox) -> None:
        """Answer `wheelmesh/<robot>/<service>/stats` from the service's own thread."""
        bus = self.bus
        self.bus.serve(
            self.keys.stats(self.name),
            None,
            lambda _request: ServiceStats(
                service=self.name, received=dict(bus.received), malformed=dict(bus.malformed)
            ),
            inbox,
        )

    def _on_signal(self, signum: int, _frame: FrameType | None) -> None:
        self.log.info("%s received, shutting down", signal.Signals(signum).name)
        self.stop.set()

    def __exit__(self, *_exc: object) -> None:
        if self.bus is not None:
            if self.bus.malformed:
                self.log.warning("malformed messages skipped: %s", dict(self.bus.malformed))
            self.bus.close()
            self.log.info("session closed")
