"""`wheelmesh recorder`: everything under `wheelmesh/<robot>/` into a Rerun recording.

Open the result with `rerun runs/<timestamp>/mission.rrd`: a top-down view of the course
with the true (green) and estimated (orange) robots and trajectories, the markers and
the boxes, beside time series of the odometry error, the wheel speeds (commanded and
measured) and the controller's state, all on the `sim_time` timeline (scene.py).

Zenoh callbacks only queue the raw sample; the node's thread decodes (counted by the
bus), buffers rows and sends them to Rerun as columns every half second (never the whole
path again). Started late or restarted, it first fetches what the sim and the odometry
still have from before (`sim/history`, `odom/history`), so a run is recorded from its
start. A restarted recorder never truncates: it writes the next free segment
(`mission.1.rrd`, ...) with the same recording id, and `rerun mission*.rrd` opens the
segments as one recording; after a SIGKILL a segment has no footer, but what was sent
(every FLUSH_EVERY_S) is on disk and reads back. SIGINT/SIGTERM flush the last batch and finalise the file, which then
passes `rerun rrd verify`. A PNG of the two trajectories and the markers is written
beside the recording for people without the viewer (picture.py).
"""

from __future__ import annotations

import argparse
import math
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import rerun as rr

from services.nodes.recorder.picture import draw_trajectories
from services.nodes.recorder.scene import (
    MARKER_COLOR,
    TIMELINE,
    TRUE_COLOR,
    blueprint,
    log_robots,
    log_series_styles,
    log_world,
)
from shared.contract.keys import Keys
from shared.contract.messages import (
    ControllerStatus,
    Marker,
    Message,
    OdometryBatch,
    SimInfo,
    StateBatch,
    rows_after,
)
from shared.core.figures import heading_error, position_error
from shared.core.history import StampedHistory
from shared.mesh.batch_history import fetch_history
from shared.mesh.bus import Bus, RawSample, RequestError
from shared.mesh.service import Node, ServiceContext, add_service_arguments

GAP_RETRY_S = 1.0  # wall s between attempts to fetch missed rows (our link may still be coming back)
GAP_GIVE_UP_S = 60.0
FLUSH_EVERY_S = 0.5  # wall time between batches sent to Rerun
ERROR_HISTORY = 600  # poses kept per stream to pair truth and estimate by stamp


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    parser.add_argument("--save", type=Path, default=Path("mission.rrd"), help="the .rrd file to write")
    parser.add_argument("--serve", action="store_true",
                        help="also serve the recording over gRPC for a viewer to connect (`rerun --connect`)")
    parser.add_argument("--connect-viewer", metavar="URL", nargs="?", const="", default=None,
                        help="also stream to a running viewer (Rerun's --connect; renamed: --connect is Zenoh's)")
    parser.add_argument("--no-png", action="store_true", help="do not write the PNG beside the recording")


def free_segment(path: Path) -> Path:
    """`path` if it does not exist, else the first free `<stem>.<n><suffix>`: a restarted
    recorder continues in a new segment and never truncates what an earlier one wrote."""
    candidate, n = path, 0
    while candidate.exists():
        n += 1
        candidate = path.with_name(f"{path.stem}.{n}{path.suffix}")
    return candidate


def run(args: argparse.Namespace) -> int:
    with ServiceContext(args, "recorder") as ctx:
        recorder = Recorder(ctx.bus, ctx.keys, ctx.stop, args.save, serve=args.serve, viewer_url=args.connect_viewer)
        recorder.run()
        if not args.no_png:
            recorder.write_png(recorder.segment.with_suffix(".png"))
    return 0


@dataclass
class _Columns:
    """Rows waiting to be sent for one entity: sim stamps and per-component values, kept as
    plain lists and turned into arrays once per flush (batches can be a few rows long)."""

    stamps: list[int] = field(default_factory=list)
    values: dict[str, list] = field(default_factory=dict)

    def add(self, stamp_ns: int, **values) -> None:
        self.stamps.append(stamp_ns)
        for name, value in values.items():
            self.values.setdefault(name, []).append(value)

    def extend(self, stamps: list[int], **values: list) -> None:
        self.stamps.extend(stamps)
        for name, value in values.items():
            self.values.setdefault(name, []).extend(value)

    def take(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        stamps = np.asarray(self.stamps, dtype=np.int64)
        values = {name: np.asarray(column, dtype=np.float64) for name, column in self.values.items()}
        self.stamps.clear()
        self.values.clear()
        return stamps, values


@dataclass(frozen=True)
class _Gap:
    """Rows missed: state after `after_state_ns` (tick `after_tick`; None: the recorder's
    first batch, nothing recorded before) and before `before_ns`, odometry after
    `after_odom_ns`."""

    after_state_ns: int
    after_tick: int | None
    after_odom_ns: int
    before_ns: int
    since: float  # wall clock (time.monotonic()) it was noticed


class Recorder(Node):
    POLL_S = 0.05  # wall s; the flush is checked at least this often

    def __init__(self, bus: Bus, keys: Keys, stop: threading.Event, path: Path, *, serve: bool = False,
                 viewer_url: str | None = None):
        super().__init__("recorder", bus, keys, stop)
        self.path = path
        self.segment = free_segment(path)  # the file this process writes: never one that exists
        self.pending: dict[str, _Columns] = {}
        self.truth: StampedHistory[tuple[float, float, float]] = StampedHistory(ERROR_HISTORY)
        self.odom: StampedHistory[tuple[float, float, float]] = StampedHistory(ERROR_HISTORY)
        self.paths: dict[str, list[tuple[float, float]]] = {"true": [], "estimated": []}
        self.path_ends: dict[str, tuple[float, float]] = {}  # the last point sent per trajectory
        self.markers: list[Marker] = []
        self.last_action = ""
        self.last_state_ns = -1  # the newest row of the sim's state recorded
        self.last_tick: int | None = None  # its tick (a gap after it is fetched from the sim's history)
        self.last_odom_ns = -1  # the newest odometry row recorded
        self.epoch: int | None = None  # the sim run recorded
        self.last_error: tuple[int, float, float] | None = None  # (stamp, m, rad) of odometry against truth
        self.gap: _Gap | None = None  # rows missed, being fetched
        self.backlog: list[StateBatch | OdometryBatch] | None = None  # what arrived meanwhile, in order
        self.next_gap_try = 0.0
        self.info: SimInfo | None = None
        self.next_flush = time.monotonic() + FLUSH_EVERY_S

        def route(message_type: type[Message], handler: Callable[[Any], None]):
            return msgspec.msgpack.Decoder(message_type), handler

        # The batches carry every tick; the per-tick keys (their newest rows) are counted only.
        self.routes = {
            keys.state: route(StateBatch, self._on_state),
            keys.odom_batch: route(OdometryBatch, self._on_odometry),
            keys.controller_status: route(ControllerStatus, self._on_status),
            keys.marker_added: route(Marker, self._on_marker),
        }

        path.parent.mkdir(parents=True, exist_ok=True)
        # One recording id per --save path: the segments of a restarted recorder open as
        # one recording (`rerun mission.rrd mission.1.rrd ...`).
        self.run_id = f"{keys.robot}-{uuid.uuid5(uuid.NAMESPACE_URL, str(path.resolve()))}"
        self.mode = ""  # the controller's, from its status
        self.rec = rr.RecordingStream("wheelmesh", recording_id=self.run_id)
        sinks = [rr.FileSink(str(self.segment))]
        if serve:
            sinks.append(rr.GrpcServerSink())
        if viewer_url is not None:
            sinks.append(rr.GrpcSink(viewer_url) if viewer_url else rr.GrpcSink())
        self.rec.set_sinks(*sinks, default_blueprint=blueprint())
        self.rec.send_recording_name(f"wheelmesh {keys.robot} {time.strftime('%Y-%m-%d %H:%M:%S')}")
        log_robots(self.rec)
        log_series_styles(self.rec)
        self.on(RawSample, self._on_sample)
        bus.subscribe_raw(keys.everything, self.inbox)
        self.serve_stats()
        self.log.info("recording %s into %s", keys.everything, self.segment)

    # -- the loop ----------------------------------------------------------------------------

    def after_event(self) -> None:
        if self.gap is not None and time.monotonic() >= self.next_gap_try:
            self._fill_gap()
        if self.info is None:
            self._log_world()
        if time.monotonic() >= self.next_flush:
            self._flush()
            self.rec.flush(timeout_sec=0.0)  # on its way to the file: a SIGKILL loses at most the last flush
            self.next_flush = time.monotonic() + FLUSH_EVERY_S

    def on_stop(self) -> None:
        self.handle_pending()
        self._flush()
        self._describe()
        self.rec.flush()
        self.rec.disconnect()  # closes the file sink: writes the footer
        self.log.info("received per key: %s", dict(sorted(self.bus.received.items())))
        if self.bus.malformed:
            self.log.warning("malformed per key: %s", dict(self.bus.malformed))
        self.log.info("recording finalised: %s", self.segment)

    def _on_sample(self, sample: RawSample) -> None:
        decoder, handler = self.routes.get(sample.key, (None, None))
        message = self.bus.decode(sample, decoder)  # counts every key, decodes ours
        if message is not None:
            handler(message)

    def _log_world(self) -> None:
        try:
            self.info = self.bus.request(self.keys.sim_info, None, SimInfo, timeout=0.5)
        except RequestError:
            return
        log_world(self.rec, self.info)
        self._describe()

    def _describe(self) -> None:
        """The run in words, beside the views (a static document, replaced as it grows)."""
        info = self.info
        lines = [f"# wheelmesh: robot `{self.keys.robot}`", ""]
        if info is not None:
            lines.append(f"- world **{info.world}**, {info.pacing}, physics {info.physics_hz:g} Hz, "
                         f"state {info.control_hz:g} Hz")
        if self.mode:
            lines.append(f"- controller **{self.mode}**")
        if self.last_tick is not None:
            lines.append(f"- recorded up to sim time {self.last_state_ns * 1e-9:.1f} s (tick {self.last_tick}); "
                         f"{len([m for m in self.markers if m.label.startswith('lap')])} drive markers")
        if self.last_error is not None:
            stamp, position, heading = self.last_error
            lines.append(f"- odometry at {stamp * 1e-9:.1f} s: {position:.4f} m and {math.degrees(heading):.2f} deg "
                         "from the truth")
        lines += ["", "Truth green, odometry orange (the wireframe body above the true one); red: markers."]
        self.rec.log("description", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN), static=True)

    # -- per message: buffer rows ---------------------------------------------------------

    def _columns(self, entity: str) -> _Columns:
        columns = self.pending.get(entity)
        if columns is None:
            columns = self.pending[entity] = _Columns()
        return columns

    def _poses(self, role: str, stamps: list[int], x: list[float], y: list[float], theta: list[float]) -> None:
        self._columns(f"world/robot/{role}").extend(stamps, x=x, y=y, theta=theta)
        self.paths[role].extend(zip(x, y, strict=True))

    def _on_state(self, batch: StateBatch) -> None:
        if batch.epoch != self.epoch:
            if self.epoch is not None:  # a restarted sim: its time starts again at zero
                self.log.warning("the simulator restarted (epoch %d): recording its rows from zero", batch.epoch)
                self.last_state_ns, self.last_tick, self.last_odom_ns = -1, None, -1
            self.epoch = batch.epoch
        if self.backlog is not None:
            self.backlog.append(batch)
            return
        fresh = [i for i, stamp in enumerate(batch.stamp_ns) if stamp > self.last_state_ns]
        if not fresh:
            return  # a tick published again
        if self.last_tick is None or batch.tick[fresh[0]] > self.last_tick + 1:
            # The first batch, or ticks missing (we were stopped, a link went down): what
            # the sim and the odometry still have comes first; until it has come, newer
            # batches wait in the backlog.
            self.gap = _Gap(self.last_state_ns, self.last_tick, self.last_odom_ns, batch.stamp_ns[fresh[0]],
                            since=time.monotonic())
            self.backlog = [batch]
            self._fill_gap()
            return
        self._record_state(batch)

    def _fill_gap(self) -> None:
        gap = self.gap
        try:
            states = fetch_history(self.bus, self.keys.sim_history, StateBatch, gap.after_state_ns, gap.before_ns)
            odometry = [] if gap.after_tick is None else fetch_history(self.bus, self.keys.odom_history, OdometryBatch,
                                                          gap.after_odom_ns)
        except RequestError as exc:
            if time.monotonic() - gap.since < GAP_GIVE_UP_S:
                self.log.info("rows missed before sim time %.3f s not fetched yet (%s): trying again",
                              gap.before_ns * 1e-9, exc)
                self.next_gap_try = time.monotonic() + GAP_RETRY_S
                return
            self.log.warning("could not fetch the rows missed before sim time %.3f s: %s", gap.before_ns * 1e-9, exc)
            states, odometry = [], []
        if states and gap.after_tick is not None and states[0].tick[0] > gap.after_tick + 1:
            # The oldest row the sim still has is later than the gap's start.
            self.bus.count_missed("state rows (beyond the sim's history)", states[0].tick[0] - gap.after_tick - 1)
        for batch in states:
            self._record_state(batch)
        for batch in odometry:
            self._record_odometry(batch)
        self.log.info("caught up on %d state and %d odometry row(s) of %s before sim time %.3f s",
                      sum(len(b.stamp_ns) for b in states), sum(len(b.stamp_ns) for b in odometry),
                      self.keys.sim_history, gap.before_ns * 1e-9)
        backlog, self.backlog, self.gap = self.backlog, None, None
        first_tick = next(b for b in backlog if isinstance(b, StateBatch)).tick[0]
        if self.last_tick is None or first_tick > self.last_tick + 1:
            if gap.after_tick is not None:
                self.bus.count_missed("state rows (beyond the sim's history)", first_tick - self.last_tick - 1)
            self.last_tick = first_tick - 1  # recorded as a hole (or the start), not looked for again
        for batch in backlog:
            (self._on_state if isinstance(batch, StateBatch) else self._on_odometry)(batch)

    def _record_state(self, batch: StateBatch) -> None:
        fresh = [i for i, stamp in enumerate(batch.stamp_ns) if stamp > self.last_state_ns]
        if not fresh:
            return
        self.last_state_ns, self.last_tick = batch.stamp_ns[-1], batch.tick[-1]
        first = fresh[0]  # rows are in time order: the fresh ones are the last
        stamps = batch.stamp_ns[first:]
        x, y, theta = batch.x[first:], batch.y[first:], batch.theta[first:]
        self._poses("true", stamps, x, y, theta)
        for stamp, pose in zip(stamps, zip(x, y, theta, strict=True), strict=True):
            self.truth.add(stamp, pose)
            self._error(stamp)
        for side in ("left", "right"):
            self._columns(f"plots/wheels/{side}/measured").extend(
                stamps, scalars=getattr(batch, f"{side}_velocity")[first:])
            self._columns(f"plots/wheels/{side}/commanded").extend(
                stamps, scalars=getattr(batch, f"command_{side}")[first:])

    def _on_odometry(self, batch: OdometryBatch) -> None:
        if self.backlog is not None:
            self.backlog.append(batch)
            return
        if self.last_odom_ns < 0 and batch.stamp_ns[0] > 0:  # the first: what the odometry has from before
            try:
                for earlier in fetch_history(self.bus, self.keys.odom_history, OdometryBatch, -1, batch.stamp_ns[0]):
                    self._record_odometry(earlier)
            except RequestError as exc:
                self.log.warning("no odometry history before sim time %.3f s: %s", batch.stamp_ns[0] * 1e-9, exc)
        self._record_odometry(batch)

    def _record_odometry(self, batch: OdometryBatch) -> None:
        if batch.stamp_ns and batch.stamp_ns[0] <= self.last_odom_ns:  # fetched already, or an older run's
            batch = rows_after([batch], self.last_odom_ns, len(batch.stamp_ns))
            if not batch.stamp_ns:
                return
        self.last_odom_ns = batch.stamp_ns[-1]
        self._poses("estimated", batch.stamp_ns, batch.x, batch.y, batch.theta)
        for stamp, x, y, theta in zip(batch.stamp_ns, batch.x, batch.y, batch.theta, strict=True):
            self.odom.add(stamp, (x, y, theta))
            self._error(stamp)

    def _error(self, stamp_ns: int) -> None:
        """Odometry against truth, once both poses of a stamp are in."""
        if stamp_ns not in self.truth or stamp_ns not in self.odom:
            return
        truth, odom = self.truth[stamp_ns], self.odom[stamp_ns]
        self.last_error = (stamp_ns, position_error(odom, truth), heading_error(odom, truth))
        self._scalar("plots/error/position_m", stamp_ns, self.last_error[1])
        self._scalar("plots/error/heading_rad", stamp_ns, self.last_error[2])

    def _scalar(self, entity: str, stamp_ns: int, value: float) -> None:
        self._columns(entity).add(stamp_ns, scalars=value)

    def _on_status(self, m: ControllerStatus) -> None:
        self._scalar("plots/controller/queue_length", m.stamp_ns, m.queue_length)
        self._scalar("plots/controller/goals_done", m.stamp_ns, m.goals_done)
        self.mode = m.mode
        if m.current_action != self.last_action:
            self.last_action = m.current_action
            self.rec.set_time(TIMELINE, duration=np.timedelta64(m.stamp_ns, "ns"))
            self.rec.log("plots/controller/action", rr.TextLog(m.current_action))

    def _on_marker(self, m: Marker) -> None:
        self.markers.append(m)
        self.rec.set_time(TIMELINE, duration=np.timedelta64(m.stamp_ns, "ns"))
        with_odom = [k for k in self.markers if k.odom is not None]
        self.rec.log("world/markers", rr.Points3D(
            [(k.odom.x, k.odom.y, 0.02) for k in with_odom], labels=[k.label or str(k.index) for k in with_odom],
            colors=[MARKER_COLOR], radii=[0.04]))
        with_truth = [k for k in self.markers if k.truth is not None]
        self.rec.log("world/markers/true", rr.Points3D(
            [(k.truth.x, k.truth.y, 0.02) for k in with_truth], colors=[TRUE_COLOR], radii=[0.03]))

    # -- batches ---------------------------------------------------------------------------

    def _flush(self) -> None:
        for entity, columns in self.pending.items():
            if not columns.stamps:
                continue
            stamps, values = columns.take()
            times = [rr.TimeColumn(TIMELINE, duration=stamps.astype("timedelta64[ns]"))]
            if "scalars" in values:
                self.rec.send_columns(entity, indexes=times, columns=rr.Scalars.columns(scalars=values["scalars"]))
            else:
                self._send_poses(entity.rsplit("/", 1)[-1], times, values["x"], values["y"], values["theta"])

    def _send_poses(self, role: str, times: list, x: np.ndarray, y: np.ndarray, theta: np.ndarray) -> None:
        """The robot's pose, and one short trajectory segment per sample from the one
        before (the view's time range draws them all)."""
        zeros = np.zeros_like(x)
        self.rec.send_columns(f"world/robot/{role}", indexes=times, columns=rr.Transform3D.columns(
            translation=np.column_stack([x, y, zeros]),
            quaternion=np.column_stack([zeros, zeros, np.sin(theta / 2), np.cos(theta / 2)])))
        previous = self.path_ends.get(role, (x[0], y[0]))
        self.path_ends[role] = (x[-1], y[-1])
        lift = np.full_like(x, 0.005)
        starts = np.column_stack([np.concatenate([[previous[0]], x[:-1]]), np.concatenate([[previous[1]], y[:-1]]),
                                  lift])
        ends = np.column_stack([x, y, lift])
        self.rec.send_columns(f"world/trajectory/{role}", indexes=times, columns=rr.LineStrips3D.columns(
            strips=np.stack([starts, ends], axis=1).astype(np.float32)))

    def write_png(self, path: Path) -> None:
        try:
            draw_trajectories(path, self.paths["true"], self.paths["estimated"], self.markers, self.info,
                              run_id=self.run_id, mode=self.mode)
            self.log.info("picture written: %s", path)
        except OSError as exc:
            self.log.error("could not write %s: %s", path, exc)
