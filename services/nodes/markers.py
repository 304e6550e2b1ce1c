"""`wheelmesh markers`: the seed's `mark_position` service, keeping every marker.

It keeps the recent true poses (from the sim's `state` batches) and odometry poses (from
`odom/batch`) by stamp. `markers/mark` records the odometry and ground-truth poses at the requested sim time
(default: the latest) with an optional label, appends it to a JSON-lines file, flushes
and fsyncs before replying, and announces it on `markers/added`. `markers` replies with
all of them. Restarted, it reloads its file, so nothing is lost, and the indices go on;
the pose streams are cached (shared/mesh/bus.py), so the poses of the last minutes are
there again. A mark is kept once per stamp and label: one asked again (a retry whose
first reply was lost) gets the marker recorded the first time.
"""

from __future__ import annotations

import argparse
import logging
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import msgspec

from shared.contract.keys import Keys
from shared.contract.messages import (
    MARK_POSES_WAIT_S,
    HistoryRequest,
    Marker,
    MarkerList,
    MarkRequest,
    OdometryBatch,
    Pose2D,
    StateBatch,
)
from shared.core.history import StampedHistory
from shared.mesh.bus import BadRequest, Bus, QueryEvent, RequestError
from shared.mesh.node import ConfigError, Node, ServiceContext, add_service_arguments
from shared.mesh.odometry_resume import OdometryStateKeeper

log = logging.getLogger("wheelmesh.markers")
POSE_DEPTH = 20_000  # poses kept per stream: 333 s of sim time at 60 Hz (a restarted odometry catches up on minutes)
MAX_LABEL_CHARS = 200
FETCH_RETRY_S = 0.5  # wall s between looks into the publishers' histories for a missing pose
FETCH_TIMEOUT_S = 1.0
# wall s a mark "now" waits for a first pose: a markers service just (re)started answers
# before its subscriptions have brought the streams' cached poses
FIRST_POSE_WAIT_S = 2.0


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
        MarkerService(ctx.bus, ctx.keys, ctx.stop, args.file, markers).run()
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


class MarkerService(Node):
    POLL_S = 0.05  # a pending mark completes within this of its poses arriving

    def __init__(self, bus: Bus, keys: Keys, stop: threading.Event, path: Path, markers: list[Marker]):
        super().__init__("markers", bus, keys, stop)
        self.path = path
        self.markers = markers
        self.odom: StampedHistory[Pose2D] = StampedHistory(POSE_DEPTH)
        self.truth: StampedHistory[Pose2D] = StampedHistory(POSE_DEPTH)
        self.pending: list[_PendingMark] = []
        path.parent.mkdir(parents=True, exist_ok=True)
        self.file = path.open("ab", buffering=0)
        self.added_pub = bus.publisher(keys.marker_added)
        self.odometry_state = OdometryStateKeeper()
        self.subscribe(keys.odom_batch, OdometryBatch, self._on_odometry)
        self.subscribe(keys.state, StateBatch, lambda batch: self._add_poses(self.truth, batch))
        self.serve(keys.markers_mark, MarkRequest, self._on_mark, deferred=True)
        self.serve(keys.markers, None, lambda _request: MarkerList(markers=self.markers))
        self.serve_read(keys.odom_resume, None, self.odometry_state.answer)
        self.serve_stats()
        self.log.info("%d marker(s) loaded from %s", len(markers), path)

    def _on_odometry(self, batch: OdometryBatch) -> None:
        self._add_poses(self.odom, batch)
        self.odometry_state.keep(batch)

    @staticmethod
    def _add_poses(history: StampedHistory[Pose2D], batch: StateBatch | OdometryBatch) -> None:
        for stamp, x, y, theta in zip(batch.stamp_ns, batch.x, batch.y, batch.theta, strict=True):
            history.add(stamp, Pose2D(x=x, y=y, theta=theta))

    def after_event(self) -> None:
        self._complete_pending()

    def on_stop(self) -> None:
        for mark in self.pending:
            if mark.stamp_ns is None:
                mark.event.reply_error("the markers service stopped before a first pose came")
            else:
                self._record(mark)
        self.file.close()

    def _on_mark(self, event: QueryEvent) -> None:
        try:
            request = event.request()
        except BadRequest as exc:
            event.reply_error(str(exc))
            return
        if len(request.label) > MAX_LABEL_CHARS:
            event.reply_error(f"label of {len(request.label)} characters; at most {MAX_LABEL_CHARS}")
            return
        now = time.monotonic()
        if request.stamp_ns is None and self._newest_stamp() is None:
            self.pending.append(_PendingMark(event, request.label, None, now + FIRST_POSE_WAIT_S))
            return
        mark = _PendingMark(event, request.label, request.stamp_ns, now + MARK_POSES_WAIT_S)
        if request.stamp_ns is None:
            mark.stamp_ns = self._newest_stamp()
        recorded = self._recorded(mark.stamp_ns, request.label)
        if recorded is not None:
            event.reply(recorded)
            return
        self.pending.append(mark)

    def _newest_stamp(self) -> int | None:
        """The newest stamp of either stream, None before the first pose."""
        known = [s for s in (self.odom.latest_stamp, self.truth.latest_stamp) if s is not None]
        return max(known) if known else None

    def _stamp_now(self, mark: _PendingMark, now: float) -> bool:
        """A mark "now" that waits for the first pose: stamped once one is in (True), or
        refused when its wait is over."""
        newest = self._newest_stamp()
        if newest is not None:
            mark.stamp_ns, mark.deadline = newest, now + MARK_POSES_WAIT_S
            return True
        if now > mark.deadline:
            mark.event.reply_error(f"no pose received within {FIRST_POSE_WAIT_S:g} s: "
                                   "is the simulator or the odometry running?")
        return False

    def _complete_pending(self) -> None:
        """Record each mark once both poses of its stamp are in, or its wait is over."""
        still = []
        now = time.monotonic()
        for mark in self.pending:
            if mark.stamp_ns is None and not self._stamp_now(mark, now):
                if now <= mark.deadline:
                    still.append(mark)
                continue
            if now >= mark.next_fetch:
                self._fetch_missing(mark)
                mark.next_fetch = now + FETCH_RETRY_S
            complete = mark.stamp_ns in self.odom and mark.stamp_ns in self.truth
            if complete or now > mark.deadline:
                if not complete:
                    self.log.warning("marker at %.3f s: %s pose of that instant missing, using the nearest earlier",
                                     mark.stamp_ns * 1e-9, "odometry" if mark.stamp_ns not in self.odom else "true")
                self._record(mark)
            else:
                still.append(mark)
        self.pending = still

    def _fetch_missing(self, mark: _PendingMark) -> None:
        """A pose of the mark's stamp that will not come live any more (the stream is past
        it: we were restarted, or it fell out of the recent poses) comes from its
        publisher's history."""
        for history, key, batch_type in ((self.truth, self.keys.sim_history, StateBatch),
                                         (self.odom, self.keys.odom_history, OdometryBatch)):
            newest = history.latest_stamp
            if mark.stamp_ns in history or newest is None or newest < mark.stamp_ns:
                continue
            try:
                batch = self.bus.request(key, HistoryRequest(after_stamp_ns=mark.stamp_ns - 1, max_rows=1),
                                         batch_type, timeout=FETCH_TIMEOUT_S)
            except RequestError as exc:
                self.log.info("pose at %.3f s not fetched yet: %s", mark.stamp_ns * 1e-9, exc)
                continue
            self._add_poses(history, batch)

    def _recorded(self, stamp_ns: int, label: str) -> Marker | None:
        for marker in reversed(self.markers):
            if marker.stamp_ns == stamp_ns and marker.label == label:
                return marker
        return None

    def _record(self, mark: _PendingMark) -> None:
        stamp = mark.stamp_ns
        recorded = self._recorded(stamp, mark.label)
        if recorded is not None:  # the same mark asked twice while it waited
            mark.event.reply(recorded)
            return
        marker = Marker(index=len(self.markers), stamp_ns=stamp, label=mark.label,
                        odom=self.odom.at_or_before(stamp), truth=self.truth.at_or_before(stamp))
        self._append(marker)
        self.markers.append(marker)
        self.added_pub.put(marker)
        mark.event.reply(marker)
        self.log.info("marker %d at %.3f s %s", marker.index, stamp * 1e-9, mark.label)


    def _append(self, marker: Marker) -> None:
        """The marker on disk before anyone hears of it. On a full disk the line is taken
        back whole (the file stays readable) and the marker is kept in memory only: the
        mission goes on, and this says so in one line per marker."""
        size = self.file.tell()
        line = memoryview(msgspec.json.encode(marker) + b"\n")
        try:
            while line:  # unbuffered: a short write (the disk filling) goes on, or raises
                line = line[self.file.write(line):]
            os.fsync(self.file.fileno())
        except OSError as exc:
            self.log.error("cannot write marker %d to %s (%s): kept in memory only", marker.index, self.path,
                           exc.strerror)
            self.file.truncate(size)


@dataclass
class _PendingMark:
    """A `markers/mark` query waiting for the poses of its stamp."""

    event: QueryEvent
    label: str
    stamp_ns: int | None  # None: "now", until the first pose is in
    deadline: float  # wall clock (time.monotonic())
    next_fetch: float = 0.0  # wall clock: when to look for missing poses in the histories
