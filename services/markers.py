"""`wheelmesh markers`: the seed's `mark_position` service, keeping every marker.

`markers/mark` records the odometry and ground-truth poses at the requested sim time
(default: the latest) with an optional label, appends it to a JSON-lines file, flushes
and fsyncs before replying, and announces it on `markers/added`. `markers` replies with
all of them. A restarted recorder reloads its file, so nothing is lost.
"""

from __future__ import annotations

import argparse
import logging
import os
import queue
import time
from pathlib import Path

import msgspec

from shared.bus import BadRequest, QueryEvent
from shared.messages import GroundTruth, Marker, MarkerList, MarkRequest, Odometry
from shared.pose_history import PoseHistory
from shared.service import ConfigError, ServiceContext, add_service_arguments

log = logging.getLogger("wheelmesh.markers")
WAIT_FOR_POSES_S = 2.0  # wall s a mark waits for the poses of its stamp to arrive


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    parser.add_argument("--file", type=Path, default=Path("markers.jsonl"),
                        help="JSON-lines file the markers are appended to (and reloaded from)")


def run(args: argparse.Namespace) -> int:
    try:
        markers = load_markers(args.file)
    except OSError as exc:
        raise ConfigError(f"cannot read {args.file}: {exc.strerror}") from exc
    with ServiceContext(args, "markers") as ctx:
        MarkerRecorder(ctx, args.file, markers).run()
    return 0


def load_markers(path: Path) -> list[Marker]:
    """Every readable marker in the file; a torn or corrupt line is reported and skipped."""
    if not path.exists():
        return []
    markers = []
    decoder = msgspec.json.Decoder(Marker)
    for number, line in enumerate(path.read_bytes().splitlines(), 1):
        if not line.strip():
            continue
        try:
            markers.append(decoder.decode(line))
        except (msgspec.DecodeError, msgspec.ValidationError) as exc:
            log.warning("%s:%d: unreadable marker skipped: %s", path, number, exc)
    return markers


class MarkerRecorder:
    def __init__(self, ctx: ServiceContext, path: Path, markers: list[Marker]):
        self.ctx = ctx
        self.path = path
        self.markers = markers
        self.odom = PoseHistory()
        self.truth = PoseHistory()
        self.pending: list[tuple[QueryEvent, MarkRequest, int, float]] = []
        path.parent.mkdir(parents=True, exist_ok=True)
        self.file = path.open("ab")
        bus, keys = ctx.bus, ctx.keys
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.added_pub = bus.publisher(keys.marker_added)
        bus.subscribe_to(keys.odom, Odometry, self.inbox)
        bus.subscribe_to(keys.ground_truth, GroundTruth, self.inbox)
        bus.serve(keys.markers_mark, MarkRequest, self._not_deferred, self.inbox)
        bus.serve(keys.markers, None, lambda _request: MarkerList(markers=self.markers), self.inbox)
        ctx.serve_stats(self.inbox)
        log.info("%d marker(s) loaded from %s", len(markers), path)

    def run(self) -> None:
        try:
            while not self.ctx.stop.is_set():
                try:
                    self._handle(self.inbox.get(timeout=0.05))
                except queue.Empty:
                    pass
                self._complete_pending()
        finally:
            for event, request, stamp, _deadline in self.pending:
                self._record(event, request, stamp)
            self.file.close()

    def _handle(self, event: object) -> None:
        if isinstance(event, Odometry):
            self.odom.add(event.stamp_ns, event.x, event.y, event.theta)
        elif isinstance(event, GroundTruth):
            self.truth.add(event.stamp_ns, event.x, event.y, event.theta)
        elif isinstance(event, QueryEvent) and str(event.query.key_expr) == self.ctx.keys.markers_mark:
            self._on_mark(event)
        elif isinstance(event, QueryEvent):
            event.answer()

    def _not_deferred(self, _request: MarkRequest) -> Marker:
        raise AssertionError("markers/mark is answered by _on_mark")

    def _on_mark(self, event: QueryEvent) -> None:
        try:
            request = event.request()
        except BadRequest as exc:
            event.reply_error(str(exc))
            return
        stamp = request.stamp_ns
        if stamp is None:
            known = [s for s in (self.odom.latest_stamp, self.truth.latest_stamp) if s is not None]
            if not known:
                event.reply_error("no pose received yet: is the simulator or the odometry running?")
                return
            stamp = max(known)
        self.pending.append((event, request, stamp, time.monotonic() + WAIT_FOR_POSES_S))

    def _complete_pending(self) -> None:
        """Record each mark once both poses of its stamp are in, or its wait is over."""
        still = []
        now = time.monotonic()
        for item in self.pending:
            event, request, stamp, deadline = item
            complete = stamp in self.odom and stamp in self.truth
            if complete or now > deadline:
                if not complete:
                    log.warning("marker at %.3f s: %s pose of that instant missing, using the nearest earlier",
                                stamp * 1e-9, "odometry" if stamp not in self.odom else "true")
                self._record(event, request, stamp)
            else:
                still.append(item)
        self.pending = still

    def _record(self, event: QueryEvent, request: MarkRequest, stamp: int) -> None:
        marker = Marker(index=len(self.markers), stamp_ns=stamp, label=request.label,
                        odom=self.odom.at_or_before(stamp), truth=self.truth.at_or_before(stamp))
        self.file.write(msgspec.json.encode(marker) + b"\n")
        self.file.flush()
        os.fsync(self.file.fileno())  # on disk before anyone hears of it
        self.markers.append(marker)
        self.added_pub.put(marker)
        event.reply(marker)
        log.info("marker %d at %.3f s %s", marker.index, stamp * 1e-9, request.label)
