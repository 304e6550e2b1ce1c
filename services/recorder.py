"""`wheelmesh recorder`: everything under `wheelmesh/<robot>/` into a Rerun recording.

Open the result with `rerun runs/<timestamp>/mission.rrd`: a top-down view of the course
with the true (green) and estimated (orange) robots and trajectories, the markers and
the boxes, beside time series of the odometry error, the wheel speeds (commanded and
measured) and the controller's state, all on the `sim_time` timeline.

Zenoh callbacks only queue the raw sample; one thread decodes, batches and sends
columns to Rerun every half second (never the whole path again). SIGINT/SIGTERM flush
the last batch and finalise the file, which then passes `rerun rrd verify`. A PNG of the
two trajectories and the markers is written beside the recording for people without
the viewer.
"""

from __future__ import annotations

import argparse
import logging
import math
import queue
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from services.trajectory_png import draw_trajectories
from shared.bus import QueryEvent, RequestError
from shared.messages import (
    ControllerStatus,
    GroundTruth,
    JointStates,
    Marker,
    Odometry,
    SimInfo,
    WheelCommand,
)
from shared.pose_history import PoseHistory
from shared.service import ServiceContext, add_service_arguments

log = logging.getLogger("wheelmesh.recorder")
TIMELINE = "sim_time"
FLUSH_EVERY_S = 0.5  # wall time between batches sent to Rerun
BODY_SIZE = (0.30, 0.26, 0.08)  # m, drawn around base_link (display only)
BODY_OFFSET = (-0.06, 0.0, 0.04)
TRUE_COLOR = (40, 180, 90)
ESTIMATED_COLOR = (240, 140, 20)
MARKER_COLOR = (220, 30, 30)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    parser.add_argument("--save", type=Path, default=Path("mission.rrd"), help="the .rrd file to write")
    parser.add_argument("--serve", action="store_true",
                        help="also serve the recording over gRPC for a viewer to connect (`rerun --connect`)")
    parser.add_argument("--connect-viewer", metavar="URL", nargs="?", const="", default=None,
                        help="also stream to a running viewer (Rerun's --connect; renamed: --connect is Zenoh's)")
    parser.add_argument("--no-png", action="store_true", help="do not write the PNG beside the recording")


def run(args: argparse.Namespace) -> int:
    with ServiceContext(args, "recorder") as ctx:
        recorder = Recorder(ctx, args.save, serve=args.serve, viewer_url=args.connect_viewer)
        recorder.run()
        if not args.no_png:
            recorder.write_png(args.save.with_suffix(".png"))
    return 0


def blueprint() -> rrb.Blueprint:
    history = rrb.VisibleTimeRanges([rrb.VisibleTimeRange(
        TIMELINE, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative())])
    top_down = rrb.Spatial3DView(
        name="course (top-down)", origin="world",
        overrides={"world/trajectory/true": history, "world/trajectory/estimated": history},
        eye_controls=rrb.EyeControls3D(position=(-1.45, 1.875, 9.0), look_target=(-1.45, 1.875, 0.0),
                                       eye_up=(0.0, 1.0, 0.0)),
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            top_down,
            rrb.Vertical(
                rrb.TimeSeriesView(name="odometry error", origin="plots/error"),
                rrb.TimeSeriesView(name="wheel speeds", origin="plots/wheels"),
                rrb.TimeSeriesView(name="controller", origin="plots/controller"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


@dataclass
class _Columns:
    """Rows waiting to be sent for one entity: sim stamps and per-component values."""

    stamps: list[int] = field(default_factory=list)
    values: dict[str, list] = field(default_factory=dict)

    def add(self, stamp_ns: int, **values) -> None:
        self.stamps.append(stamp_ns)
        for name, value in values.items():
            self.values.setdefault(name, []).append(value)


class Recorder:
    def __init__(self, ctx: ServiceContext, path: Path, *, serve: bool = False, viewer_url: str | None = None):
        self.ctx = ctx
        self.path = path
        self.keys = ctx.keys
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        # The bus's own counters, so `recorder/stats` reports what was recorded.
        self.received: Counter[str] = ctx.bus.received
        self.malformed: Counter[str] = ctx.bus.malformed
        self.pending: dict[str, _Columns] = {}
        self.truth = PoseHistory(600)
        self.odom = PoseHistory(600)
        self.paths: dict[str, list[tuple[float, float]]] = {"true": [], "estimated": []}
        self.markers: list[Marker] = []
        self.last_action = ""
        self.world_logged = False
        self.info: SimInfo | None = None
        prefix = self.keys.prefix + "/"
        self.decoders = {
            "ground_truth": (msgspec.msgpack.Decoder(GroundTruth), self._on_truth),
            "odom": (msgspec.msgpack.Decoder(Odometry), self._on_odom),
            "joint_states": (msgspec.msgpack.Decoder(JointStates), self._on_joints),
            "cmd/wheels": (msgspec.msgpack.Decoder(WheelCommand), self._on_command),
            "controller/status": (msgspec.msgpack.Decoder(ControllerStatus), self._on_status),
            "markers/added": (msgspec.msgpack.Decoder(Marker), self._on_marker),
        }
        self._prefix_len = len(prefix)

        path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream("wheelmesh", recording_id=f"{self.keys.robot}-{int(time.time())}")
        sinks = [rr.FileSink(str(path))]
        if serve:
            sinks.append(rr.GrpcServerSink())
        if viewer_url is not None:
            sinks.append(rr.GrpcSink(viewer_url) if viewer_url else rr.GrpcSink())
        self.rec.set_sinks(*sinks, default_blueprint=blueprint())
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for role, color in (("true", TRUE_COLOR), ("estimated", ESTIMATED_COLOR)):
            half = [s / 2 for s in BODY_SIZE]
            self.rec.log(f"world/robot/{role}/body", rr.Boxes3D(centers=[BODY_OFFSET], half_sizes=[half],
                         colors=[color], fill_mode="solid"), static=True)
            self.rec.log(f"world/robot/{role}/heading", rr.Arrows3D(origins=[(0, 0, 0.09)], vectors=[(0.25, 0, 0)],
                         colors=[color]), static=True)
        ctx.bus.subscribe_raw(self.keys.everything, self._on_sample)
        ctx.serve_stats(self.inbox)
        log.info("recording %s into %s", self.keys.everything, path)

    # -- input (Zenoh's thread: queue only) ----------------------------------------------

    def _on_sample(self, sample) -> None:
        self.inbox.put((str(sample.key_expr), sample.payload.to_bytes()))

    # -- the recording thread -------------------------------------------------------------

    def run(self) -> None:
        next_flush = time.monotonic() + FLUSH_EVERY_S
        while not self.ctx.stop.is_set():
            if not self.world_logged:
                self._log_world()
            try:
                self._handle(self.inbox.get(timeout=0.05))
            except queue.Empty:
                pass
            if time.monotonic() >= next_flush:
                self._flush()
                next_flush = time.monotonic() + FLUSH_EVERY_S
        self._drain()
        self._flush()
        self.rec.flush()
        self.rec.disconnect()  # closes the file sink: writes the footer
        log.info("received per key: %s", dict(sorted(self.received.items())))
        if self.malformed:
            log.warning("malformed per key: %s", dict(self.malformed))
        log.info("recording finalised: %s", self.path)

    def _drain(self) -> None:
        while True:
            try:
                self._handle(self.inbox.get_nowait())
            except queue.Empty:
                return

    def _handle(self, event: object) -> None:
        if isinstance(event, QueryEvent):
            event.answer()
        else:
            self._decode(*event)

    def _decode(self, key: str, payload: bytes) -> None:
        self.received[key] += 1
        entry = self.decoders.get(key[self._prefix_len:])
        if entry is None:
            return
        decoder, handler = entry
        try:
            message = decoder.decode(payload)
        except (msgspec.DecodeError, msgspec.ValidationError):
            self.malformed[key] += 1
            return
        handler(message)

    def _log_world(self) -> None:
        try:
            info = self.ctx.bus.request(self.keys.sim_info, None, SimInfo, timeout=0.5)
        except RequestError:
            return
        self.world_logged = True
        self.info = info
        corners = [(x, y, 0.002) for x, y in info.course]
        self.rec.log("world/course", rr.LineStrips3D([corners + corners[:1]], colors=[(150, 150, 150)],
                     radii=[0.01]), static=True)
        self.rec.log("world/boxes", rr.Boxes3D(
            centers=[b.center for b in info.boxes], half_sizes=[[s / 2 for s in b.size] for b in info.boxes],
            labels=[b.name for b in info.boxes], colors=[(200, 140, 60)], fill_mode="solid"), static=True)
        xs = [x for x, _ in info.course]
        ys = [y for _, y in info.course]
        centre = ((min(xs) + max(xs)) / 2, (min(ys) + max(ys)) / 2, -0.001)
        half = ((max(xs) - min(xs)) / 2 + 1.5, (max(ys) - min(ys)) / 2 + 1.5, 0.001)
        self.rec.log("world/ground", rr.Boxes3D(centers=[centre], half_sizes=[half], colors=[(225, 225, 220)],
                     fill_mode="solid"), static=True)

    # -- per message: buffer rows ---------------------------------------------------------

    def _columns(self, entity: str) -> _Columns:
        columns = self.pending.get(entity)
        if columns is None:
            columns = self.pending[entity] = _Columns()
        return columns

    def _pose(self, role: str, stamp_ns: int, x: float, y: float, theta: float) -> None:
        quaternion = (0.0, 0.0, math.sin(theta / 2), math.cos(theta / 2))
        self._columns(f"world/robot/{role}").add(stamp_ns, translation=(x, y, 0.0), quaternion=quaternion)
        path = self.paths[role]
        previous = path[-1] if path else (x, y)
        path.append((x, y))
        # One short segment per sample: the view's time range draws them all.
        self._columns(f"world/trajectory/{role}").add(
            stamp_ns, strips=[(previous[0], previous[1], 0.005), (x, y, 0.005)])

    def _on_truth(self, m: GroundTruth) -> None:
        self._pose("true", m.stamp_ns, m.x, m.y, m.theta)
        self.truth.add(m.stamp_ns, m.x, m.y, m.theta)
        self._error(m.stamp_ns)

    def _on_odom(self, m: Odometry) -> None:
        self._pose("estimated", m.stamp_ns, m.x, m.y, m.theta)
        self.odom.add(m.stamp_ns, m.x, m.y, m.theta)
        self._error(m.stamp_ns)

    def _error(self, stamp_ns: int) -> None:
        """Odometry against truth, once both poses of a stamp are in."""
        if stamp_ns not in self.truth or stamp_ns not in self.odom:
            return
        t, o = self.truth.poses[stamp_ns], self.odom.poses[stamp_ns]
        self._scalar("plots/error/position_m", stamp_ns, math.hypot(o.x - t.x, o.y - t.y))
        heading = (o.theta - t.theta + math.pi) % (2 * math.pi) - math.pi
        self._scalar("plots/error/heading_rad", stamp_ns, heading)

    def _scalar(self, entity: str, stamp_ns: int, value: float) -> None:
        self._columns(entity).add(stamp_ns, scalars=value)

    def _on_joints(self, m: JointStates) -> None:
        for name, velocity in zip(m.name, m.velocity, strict=False):
            side = name.split("_", 1)[0]
            self._scalar(f"plots/wheels/{side}/measured", m.stamp_ns, velocity)

    def _on_command(self, m: WheelCommand) -> None:
        self._scalar("plots/wheels/left/commanded", m.stamp_ns, m.left)
        self._scalar("plots/wheels/right/commanded", m.stamp_ns, m.right)

    def _on_status(self, m: ControllerStatus) -> None:
        self._scalar("plots/controller/queue_length", m.stamp_ns, m.queue_length)
        self._scalar("plots/controller/goals_done", m.stamp_ns, m.goals_done)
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
            times = [rr.TimeColumn(TIMELINE, duration=np.array(columns.stamps, dtype="timedelta64[ns]"))]
            values = columns.values
            if "scalars" in values:
                data = rr.Scalars.columns(scalars=np.asarray(values["scalars"], dtype=np.float64))
            elif "strips" in values:
                data = rr.LineStrips3D.columns(strips=np.asarray(values["strips"], dtype=np.float32))
            else:
                data = rr.Transform3D.columns(translation=np.asarray(values["translation"]),
                                              quaternion=np.asarray(values["quaternion"]))
            self.rec.send_columns(entity, indexes=times, columns=data)
            columns.stamps.clear()
            columns.values.clear()

    def write_png(self, path: Path) -> None:
        try:
            draw_trajectories(path, self.paths["true"], self.paths["estimated"], self.markers, self.info)
            log.info("picture written: %s", path)
        except OSError as exc:
            log.error("could not write %s: %s", path, exc)
