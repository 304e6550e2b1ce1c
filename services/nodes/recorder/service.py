"""`wheelmesh recorder`: everything under `wheelmesh/<robot>/` into a Rerun recording.

Open the result with `rerun runs/<timestamp>/mission.rrd`: a top-down view of the course
with the true (green) and estimated (orange) robots and trajectories, the markers and
the boxes, beside time series of the odometry error, the wheel speeds (commanded and
measured), the per-lap figures and the controller's state timeline, all on the `sim_time`
and `tick` timelines (scene.py).

Zenoh callbacks only queue the raw sample; the node's thread decodes (counted by the
bus), buffers rows and sends them to Rerun as columns every half second (never the whole
path again). Started late or restarted, it first fetches what the sim and the odometry
still have from before (`sim/history`, `odom/history`), so a run is recorded from its
start. A restarted recorder never truncates: it writes the next free segment
(`mission.1.rrd`, ...) with the same recording id, and `rerun mission*.rrd` opens the
segments as one recording; after a SIGKILL a segment has no footer, but what was sent
(every FLUSH_EVERY_S) is on disk and reads back. SIGINT/SIGTERM flush the last batch and
finalise the file, which then passes `rerun rrd verify`. A PNG of the two trajectories and the markers is written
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

from services.nodes.recorder.picture import draw_trajectories, lap_figures
from services.nodes.recorder.scene import (
    ACTION_ENTITY,
    ERROR_ENTITY,
    ESTIMATE_ENTITY,
    ESTIMATED_COLOR,
    MARKER_COLOR,
    TICK_TIMELINE,
    TIMELINE,
    TRAJECTORY_HEIGHT,
    TRUE_COLOR,
    TRUTH_ENTITY,
    WHEELS_ENTITY,
    blueprint,
    log_estimate_frames,
    log_styles,
    log_true_robot,
    log_world,
    wheel_entity,
)
from shared.contract.course import parse_leg_label
from shared.contract.keys import Keys
from shared.contract.messages import (
    BASE_FRAME,
    ODOM_FRAME,
    ControllerStatus,
    Marker,
    Message,
    OdometryBatch,
    SimInfo,
    StateBatch,
    Transform,
    rows_after,
)
from shared.core.figures import heading_error, position_error
from shared.core.history import StampedHistory
from shared.mesh.batch_history import HISTORY_ROWS, fetch_history
from shared.mesh.bus import Bus, RawSample, RequestError
from shared.mesh.service import Node, ServiceContext, add_service_arguments, free_segment

GAP_RETRY_S = 1.0  # wall s between attempts to fetch missed rows (our link may still be coming back)
GAP_GIVE_UP_S = 60.0
FLUSH_EVERY_S = 0.5  # wall time between batches sent to Rerun
FINAL_FLUSH_S = 8.0  # wall s the last flush may take (a viewer sink that cannot connect would block it)
# Poses kept per stream to pair truth and estimate by stamp: as many as a history fetch
# can bring at once (a late recorder catches up on minutes of both).
ERROR_HISTORY = HISTORY_ROWS
STRIP_NS = 1_000_000_000  # a trajectory is sent as one strip per second of sim time,
STRIP_EVERY = 6  # of every 6th pose (10 Hz, 15 mm apart at full speed: a line; every pose is in the transforms)
CHI2_2DOF_95 = 5.991  # the 95 % quantile of chi-square with 2 degrees of freedom: the ellipse's scale
ELLIPSE_POINTS = 48
WHEEL_EVERY_TICKS = 6  # the wheels' drawn rotation at 10 Hz: a picture, not a measurement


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

    def take(self, count: int | None = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """The first `count` rows (all by default) as arrays, removed from the buffer."""
        count = len(self.stamps) if count is None else count
        stamps = np.asarray(self.stamps[:count], dtype=np.int64)
        values = {name: np.asarray(column[:count], dtype=np.float64) for name, column in self.values.items()}
        del self.stamps[:count]
        for column in self.values.values():
            del column[:count]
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
        self.strips: dict[str, _Columns] = {"true": _Columns(), "estimated": _Columns()}  # points not yet in a strip
        self.strip_ends: dict[str, tuple[float, float]] = {}  # the last point sent per trajectory
        self.truth: StampedHistory[tuple[float, float, float]] = StampedHistory(ERROR_HISTORY)
        self.odom: StampedHistory[tuple[float, float, float]] = StampedHistory(ERROR_HISTORY)
        self.paths: dict[str, list[tuple[float, float]]] = {"true": [], "estimated": []}
        self.markers: list[Marker] = []
        self.laps_logged = 0  # laps whose figures are series already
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
        self.wheel_joints: dict[str, rr.urdf.UrdfJoint] = {}
        self.estimate_frames = (ODOM_FRAME, BASE_FRAME)  # until the transform names them
        self.uncertainty: tuple | None = None  # the newest odometry covariance not drawn yet
        self.next_flush = time.monotonic() + FLUSH_EVERY_S

        def route(message_type: type[Message], handler: Callable[[Any], None]):
            return msgspec.msgpack.Decoder(message_type), handler

        # The batches carry every tick; the per-tick keys (their newest rows) are counted only.
        self.routes = {
            keys.state: route(StateBatch, self._on_state),
            keys.odom_batch: route(OdometryBatch, self._on_odometry),
            keys.tf_odom_base_link: route(Transform, self._on_transform),
            keys.controller_status: route(ControllerStatus, self._on_status),
            keys.marker_added: route(Marker, self._on_marker),
        }

        path.parent.mkdir(parents=True, exist_ok=True)
        # One recording id per --save path: the segments of a restarted recorder open as
        # one recording (`rerun mission.rrd mission.1.rrd ...`).
        self.run_id = f"{keys.robot}-{uuid.uuid5(uuid.NAMESPACE_URL, str(path.resolve()))}"
        self.mode = ""  # the controller's, from its status
        self.rec = rr.RecordingStream("wheelmesh", recording_id=self.run_id)
        self.rec.set_log_time_enabled(False)  # sim time and tick are the timelines; wall time means nothing here
        sinks = [rr.FileSink(str(self.segment))]
        if serve:
            sinks.append(rr.GrpcServerSink())
        if viewer_url is not None:
            sinks.append(rr.GrpcSink(viewer_url) if viewer_url else rr.GrpcSink())
        self.rec.set_sinks(*sinks, default_blueprint=blueprint())
        self.rec.send_recording_name(f"wheelmesh {keys.robot} {time.strftime('%Y-%m-%d %H:%M:%S')}")
        log_styles(self.rec)
        log_estimate_frames(self.rec, *self.estimate_frames)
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
        self._flush(final=True)
        self._describe()
        try:
            self.rec.flush(timeout_sec=FINAL_FLUSH_S)
        except Exception as exc:  # noqa: BLE001  (the SDK raises its own: a viewer sink that never connected)
            self.log.warning("not everything reached the viewer: %s", exc)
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
        self.wheel_joints = log_true_robot(self.rec, self.info)
        self._describe()

    def _describe(self) -> None:
        """The run in words, beside the views (a static document, replaced as it grows)."""
        info = self.info
        lines = [f"# wheelmesh: robot `{self.keys.robot}`", ""]
        if info is not None:
            lines.append(f"- world **{info.world}**, {info.pacing}, physics {info.physics_hz:g} Hz, "
                         f"state {info.control_hz:g} Hz; nominal wheel radius {info.nominal.radius:g} m, "
                         f"separation {info.nominal.separation:g} m")
        if self.mode:
            lines.append(f"- controller **{self.mode}**")
        if self.last_tick is not None:
            lines.append(f"- recorded up to sim time {self.last_state_ns * 1e-9:.1f} s (tick {self.last_tick}); "
                         f"{len([m for m in self.markers if parse_leg_label(m.label)])} drive markers")
        laps = lap_figures(self.markers)
        if laps:
            lap, error, distance = laps[-1]
            lines.append(f"- after lap {lap}: odometry {error * 1000:.1f} mm from the truth, the robot "
                         f"{distance * 1000:.1f} mm from its start")
        if self.last_error is not None:
            stamp, position, heading = self.last_error
            lines.append(f"- odometry at {stamp * 1e-9:.1f} s: {position:.4f} m and {math.degrees(heading):.2f} deg "
                         "from the truth")
        lines += ["", "Truth green (the robot from its URDF), odometry orange (the wireframe above it); "
                  "red: markers, labelled for the lap of the newest."]
        self.rec.log("description", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN), static=True)

    def _set_time(self, stamp_ns: int) -> None:
        """The time of the next `log` call (single events; rows go out as columns)."""
        self.rec.set_time(TIMELINE, duration=np.timedelta64(stamp_ns, "ns"))
        if self.info is not None:
            self.rec.set_time(TICK_TIMELINE, sequence=round(stamp_ns * self.info.control_hz * 1e-9))

    # -- per message: buffer rows ---------------------------------------------------------

    def _columns(self, entity: str) -> _Columns:
        columns = self.pending.get(entity)
        if columns is None:
            columns = self.pending[entity] = _Columns()
        return columns

    def _poses(self, role: str, entity: str, stamps: list[int], x: list[float], y: list[float],
               theta: list[float]) -> None:
        self._columns(entity).extend(stamps, x=x, y=y, theta=theta)
        self.strips[role].extend(stamps, x=x, y=y)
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
        self._poses("true", TRUTH_ENTITY, stamps, x, y, theta)
        for stamp, pose in zip(stamps, zip(x, y, theta, strict=True), strict=True):
            self.truth.add(stamp, pose)
            self._error(stamp)
        self._columns(WHEELS_ENTITY).extend(  # the columns of scene.SERIES[WHEELS_ENTITY]
            stamps, series=list(zip(batch.left_velocity[first:], batch.command_left[first:],
                                    batch.right_velocity[first:], batch.command_right[first:], strict=True)))
        drawn = [i for i in range(first, len(batch.tick)) if batch.tick[i] % WHEEL_EVERY_TICKS == 0]
        for joint, positions in zip(batch.joints, (batch.left_position, batch.right_position), strict=True):
            if joint in self.wheel_joints and drawn:
                self._columns(wheel_entity(joint)).extend([batch.stamp_ns[i] for i in drawn],
                                                           angle=[positions[i] for i in drawn])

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
        if batch.pose_covariance:  # the newest, drawn at the next flush
            self.uncertainty = (batch.stamp_ns[-1], batch.x[-1], batch.y[-1], batch.pose_covariance[-1])
        self._poses("estimated", ESTIMATE_ENTITY, batch.stamp_ns, batch.x, batch.y, batch.theta)
        for stamp, x, y, theta in zip(batch.stamp_ns, batch.x, batch.y, batch.theta, strict=True):
            self.odom.add(stamp, (x, y, theta))
            self._error(stamp)

    def _on_transform(self, m: Transform) -> None:
        """The estimate's frames as the odometry names them (its poses come in the batches)."""
        if (m.parent_frame, m.child_frame) != self.estimate_frames:
            self.estimate_frames = (m.parent_frame, m.child_frame)
            log_estimate_frames(self.rec, *self.estimate_frames)

    def _error(self, stamp_ns: int) -> None:
        """Odometry against truth, once both poses of a stamp are in."""
        if stamp_ns not in self.truth or stamp_ns not in self.odom:
            return
        truth, odom = self.truth[stamp_ns], self.odom[stamp_ns]
        self.last_error = (stamp_ns, position_error(odom, truth), heading_error(odom, truth))
        self._columns(ERROR_ENTITY).add(stamp_ns, series=self.last_error[1:])

    def _on_status(self, m: ControllerStatus) -> None:
        self._columns("plots/controller/queue_length").add(m.stamp_ns, scalars=m.queue_length)
        self._columns("plots/controller/goals_done").add(m.stamp_ns, scalars=m.goals_done)
        self.mode = m.mode
        if m.current_action != self.last_action:
            self.last_action = m.current_action
            self._set_time(m.stamp_ns)
            # Two lanes: the kind of action (coloured, see scene.ACTION_KINDS) and the action itself.
            self.rec.log(ACTION_ENTITY, rr.StateChange(state=[m.current_action.split()[0], m.current_action]))

    def _on_marker(self, m: Marker) -> None:
        self.markers.append(m)
        self._set_time(m.stamp_ns)
        with_odom = [k for k in self.markers if k.odom is not None]
        self.rec.log("world/markers", rr.Points3D(
            [(k.odom.x, k.odom.y, 0.02) for k in with_odom], colors=[MARKER_COLOR], radii=[0.04]))
        # The newest lap's markers labelled, with the mission's start and end (all of them
        # would be past the viewer's label limit).
        lap = max((leg[0] for leg in map(parse_leg_label, (k.label for k in self.markers)) if leg), default=None)
        this_lap = [k for k in with_odom if self._lap_of(k) in (lap, None)]
        self.rec.log("world/markers/this_lap", rr.Points3D(
            [(k.odom.x, k.odom.y, 0.03) for k in this_lap], labels=[k.label or str(k.index) for k in this_lap],
            colors=[MARKER_COLOR], radii=[0.05]))
        with_truth = [k for k in self.markers if k.truth is not None]
        self.rec.log("world/markers/true", rr.Points3D(
            [(k.truth.x, k.truth.y, 0.02) for k in with_truth], colors=[TRUE_COLOR], radii=[0.03]))
        laps = lap_figures(self.markers)
        for lap_number, error, distance in laps[self.laps_logged:]:
            self.rec.log("plots/laps/odometry_error_m", rr.Scalars(error))
            self.rec.log("plots/laps/distance_from_start_m", rr.Scalars(distance))
            self.log.info("lap %d: odometry %.4f m from the truth, the robot %.4f m from its start",
                          lap_number, error, distance)
        self.laps_logged = len(laps)

    @staticmethod
    def _lap_of(marker: Marker) -> int | None:
        """The lap of a drive's marker, None for others (the mission's start and end)."""
        leg = parse_leg_label(marker.label)
        return leg[0] if leg else None

    # -- batches ---------------------------------------------------------------------------

    def _times(self, stamps: np.ndarray) -> list[rr.TimeColumn]:
        times = [rr.TimeColumn(TIMELINE, duration=stamps.astype("timedelta64[ns]"))]
        if self.info is not None:
            # Exact: a stamp is a whole number of physics steps, a tick a fixed number of them.
            ticks = np.rint(stamps * (self.info.control_hz * 1e-9)).astype(np.int64)
            times.append(rr.TimeColumn(TICK_TIMELINE, sequence=ticks))
        return times

    def _flush(self, *, final: bool = False) -> None:
        if self.info is None and not final:
            return  # the tick timeline needs the sim's rates: wait for sim/info
        for entity, columns in self.pending.items():
            if not columns.stamps:
                continue
            stamps, values = columns.take()
            times = self._times(stamps)
            if "scalars" in values:
                self.rec.send_columns(entity, indexes=times, columns=rr.Scalars.columns(scalars=values["scalars"]))
            elif "series" in values:  # several series of one entity, a row of values per stamp
                self.rec.send_columns(entity, indexes=times, columns=rr.Scalars.columns(scalars=values["series"]))
            elif "angle" in values:
                self._send_wheel(entity, times, values["angle"])
            else:
                self._send_poses(entity, times, values["x"], values["y"], values["theta"])
        for role, points in self.strips.items():
            self._send_strips(role, points, final=final)
        self._send_uncertainty()

    def _send_uncertainty(self) -> None:
        """The 95 % ellipse of the odometry's position covariance, around its newest pose."""
        if self.uncertainty is None:
            return
        stamp, x, y, (xx, xy, _xt, yy, _yt, _tt) = self.uncertainty
        self.uncertainty = None
        values, vectors = np.linalg.eigh(np.array([[xx, xy], [xy, yy]]))
        if values.max() <= 0.0:
            return
        angles = np.linspace(0.0, 2.0 * np.pi, ELLIPSE_POINTS)
        circle = np.stack([np.cos(angles), np.sin(angles)])
        points = vectors @ (np.sqrt(CHI2_2DOF_95 * np.clip(values, 0.0, None))[:, None] * circle)
        strip = np.column_stack([points[0] + x, points[1] + y, np.full(ELLIPSE_POINTS, 0.02)])
        self._set_time(stamp)
        self.rec.log(f"{ESTIMATE_ENTITY}/uncertainty", rr.LineStrips3D([strip], colors=[ESTIMATED_COLOR],
                                                                       radii=[0.004]))

    def _send_poses(self, entity: str, times: list, x: np.ndarray, y: np.ndarray, theta: np.ndarray) -> None:
        # The true base_link is on the wheel axle (the URDF's), the odometry's on the ground.
        height = np.full_like(x, self.info.nominal.radius if entity == TRUTH_ENTITY and self.info else 0.0)
        zeros = np.zeros_like(x)
        self.rec.send_columns(entity, indexes=times, columns=rr.Transform3D.columns(
            translation=np.column_stack([x, y, height]),
            quaternion=np.column_stack([zeros, zeros, np.sin(theta / 2), np.cos(theta / 2)])))

    def _send_wheel(self, entity: str, times: list, angles: np.ndarray) -> None:
        joint = self.wheel_joints[entity.rsplit("/", 1)[-1]]
        # The frames were logged once (scene.log_true_robot): only the motion per row.
        moving = {rr.Transform3D.descriptor_translation().component, rr.Transform3D.descriptor_quaternion().component}
        columns = [c for c in joint.compute_transform_columns(angles.tolist(), clamp=False)
                   if c.component_descriptor().component in moving]
        self.rec.send_columns(entity, indexes=times, columns=columns)

    def _send_strips(self, role: str, points: _Columns, *, final: bool) -> None:
        """One line strip per whole second of sim time (every STRIP_EVERY-th point and the
        last), stamped at its last point and starting where the one before ended; the
        current second waits unless `final`."""
        if not points.stamps:
            return
        seconds = np.asarray(points.stamps, dtype=np.int64) // STRIP_NS
        complete = len(seconds) if final else int(np.searchsorted(seconds, seconds[-1]))
        if complete == 0:
            return
        stamps, values = points.take(complete)
        x, y = values["x"], values["y"]
        cuts = np.flatnonzero(np.diff(seconds[:complete])) + 1
        strips, ends = [], []
        previous = self.strip_ends.get(role, (x[0], y[0]))
        for xs, ys, last in zip(np.split(x, cuts), np.split(y, cuts), np.split(stamps, cuts), strict=True):
            index = np.arange(len(xs))
            drawn = (index % STRIP_EVERY == STRIP_EVERY - 1) | (index == len(xs) - 1)
            xs, ys = xs[drawn], ys[drawn]
            strip = np.column_stack([np.concatenate([[previous[0]], xs]), np.concatenate([[previous[1]], ys]),
                                     np.full(len(xs) + 1, TRAJECTORY_HEIGHT[role])])
            strips.append(strip.astype(np.float32))
            ends.append(last[-1])
            previous = (xs[-1], ys[-1])
        self.strip_ends[role] = previous
        self.rec.send_columns(f"world/trajectory/{role}", indexes=self._times(np.asarray(ends, dtype=np.int64)),
                              columns=rr.LineStrips3D.columns(strips=strips))

    def write_png(self, path: Path) -> None:
        try:
            draw_trajectories(path, self.paths["true"], self.paths["estimated"], self.markers, self.info,
                              run_id=self.run_id, mode=self.mode)
            self.log.info("picture written: %s", path)
        except OSError as exc:
            self.log.error("could not write %s: %s", path, exc)
