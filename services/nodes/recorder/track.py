"""One robot's streams in the recording: its rows buffered as Rerun columns, its
odometry error, its markers, laps and controller state.

A `RobotTrack` writes only under its robot's entities (`RobotScene`). The rows it is
given come from its `StreamFollower` (follow.py: each row once, in order, gaps fetched
from the histories); the recorder node (service.py) owns the recording, routes each
sample to its robot's track and sends the buffered columns to Rerun every half second.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
import rerun as rr

from services.nodes.recorder.follow import StreamFollower
from services.nodes.recorder.picture import OWN_ESTIMATE_COLORS, lap_figures
from services.nodes.recorder.scene import (
    MARKER_COLOR,
    TICK_TIMELINE,
    TIMELINE,
    TRAJECTORY_HEIGHT,
    TRAJECTORY_RADIUS,
    RobotScene,
    log_estimate_frames,
)
from shared.contract.course import parse_leg_label
from shared.contract.keys import Keys
from shared.contract.messages import (
    BASE_FRAME,
    ODOM_FRAME,
    ControllerStatus,
    Marker,
    OdometryBatch,
    StateBatch,
    Transform,
)
from shared.core.figures import heading_error, position_error
from shared.core.history import StampedHistory
from shared.mesh.batch_history import HISTORY_ROWS
from shared.mesh.bus import Bus

# Poses kept per stream to pair truth and estimate by stamp: as many as a history fetch
# can bring at once (a late recorder catches up on minutes of both).
ERROR_HISTORY = HISTORY_ROWS
STRIP_NS = 1_000_000_000  # a trajectory is sent as one strip per second of sim time,
STRIP_EVERY = 6  # of every 6th pose (10 Hz, 15 mm apart at full speed: a line; every pose is in the transforms)
CHI2_2DOF_95 = 5.991  # the 95 % quantile of chi-square with 2 degrees of freedom: the ellipse's scale
ELLIPSE_POINTS = 48
WHEEL_EVERY_TICKS = 6  # the wheels' drawn rotation at 10 Hz: a picture, not a measurement
PATH_POINTS = 10_000  # at most, per trajectory, kept for the picture (about 1 MB)


class DecimatedPath:
    """A trajectory's points for the picture, in memory that does not grow with the run:
    every `stride`-th point is kept; past `limit` kept, every other one goes and the
    stride doubles, so a run of any length keeps between half the limit and all of it,
    evenly spread in time; the newest point is always in `points` (the picture's end).
    (A list of every pose grew by about 18 KB per second of sim time: 65 MB an hour.)"""

    def __init__(self, limit: int = PATH_POINTS):
        self.limit = limit
        self.stride = 1
        self._seen = 0
        self._kept: list[tuple[float, float]] = []
        self._newest: tuple[float, float] | None = None

    def extend(self, points) -> None:
        for point in points:
            if self._seen % self.stride == 0:
                self._kept.append(point)
            self._seen += 1
            self._newest = point
        while len(self._kept) > self.limit:
            self._kept = self._kept[::2]
            self.stride *= 2

    @property
    def points(self) -> list[tuple[float, float]]:
        ends = (self._seen - 1) % self.stride == 0  # the newest is a kept one
        return self._kept if ends or self._newest is None else [*self._kept, self._newest]


@dataclass
class Columns:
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


class Recording:
    """What the tracks share: the stream, the columns waiting per entity, the timelines."""

    def __init__(self, rec: rr.RecordingStream):
        self.rec = rec
        self.pending: dict[str, Columns] = {}
        self.control_hz: float | None = None  # from sim/info: the tick timeline needs it

    def columns(self, entity: str) -> Columns:
        columns = self.pending.get(entity)
        if columns is None:
            columns = self.pending[entity] = Columns()
        return columns

    def set_time(self, stamp_ns: int) -> None:
        """The time of the next `log` call (single events; rows go out as columns)."""
        self.rec.set_time(TIMELINE, duration=np.timedelta64(stamp_ns, "ns"))
        if self.control_hz is not None:
            self.rec.set_time(TICK_TIMELINE, sequence=round(stamp_ns * self.control_hz * 1e-9))

    def times(self, stamps: np.ndarray) -> list[rr.TimeColumn]:
        times = [rr.TimeColumn(TIMELINE, duration=stamps.astype("timedelta64[ns]"))]
        if self.control_hz is not None:
            # Exact: a stamp is a whole number of physics steps, a tick a fixed number of them.
            ticks = np.rint(stamps * (self.control_hz * 1e-9)).astype(np.int64)
            times.append(rr.TimeColumn(TICK_TIMELINE, sequence=ticks))
        return times


class RobotTrack:
    """One robot's part of the recording (see the module docstring)."""

    def __init__(self, recording: Recording, bus: Bus, keys: Keys, scene: RobotScene, log: logging.Logger):
        self.recording = recording
        self.rec = recording.rec
        self.keys = keys
        self.scene = scene
        self.log = log
        self.strips: dict[str, Columns] = {"true": Columns(), "estimated": Columns()}  # points not yet in a strip
        self.strip_ends: dict[str, tuple[float, float]] = {}  # the last point sent per trajectory
        self.truth: StampedHistory[tuple[float, float, float]] = StampedHistory(ERROR_HISTORY)
        self.odom: StampedHistory[tuple[float, float, float]] = StampedHistory(ERROR_HISTORY)
        self.paths: dict[str, DecimatedPath] = {"true": DecimatedPath(), "estimated": DecimatedPath()}
        self.estimate_ends: dict[str, tuple[int, float, float]] = {}  # estimators of your own: newest row
        self.markers: list[Marker] = []
        self.laps_logged = 0  # laps whose figures are series already
        self.last_action = ""
        self.last_error: tuple[int, float, float] | None = None  # (stamp, m, rad) of odometry against truth
        # The rows, each once and in order (gaps fetched from the histories): follow.py.
        self.follower = StreamFollower(bus, keys, log, record_state=self._record_state,
                                       record_odometry=self._record_odometry)
        self.wheel_joints: dict[str, rr.urdf.UrdfJoint] = {}  # joint name -> the URDF's joint, once it is drawn
        self.estimate_frames = (ODOM_FRAME, BASE_FRAME)  # until the transform names them
        self.uncertainty: tuple | None = None  # the newest odometry covariance not drawn yet
        self.mode = ""  # the controller's, from its status
        log_estimate_frames(self.rec, scene, *self.estimate_frames)

    # -- per message: buffer rows ---------------------------------------------------------

    def _poses(self, role: str, entity: str, stamps: list[int], x: list[float], y: list[float],
               theta: list[float]) -> None:
        self.recording.columns(entity).extend(stamps, x=x, y=y, theta=theta)
        self.strips[role].extend(stamps, x=x, y=y)
        self.paths[role].extend(zip(x, y, strict=True))

    def _record_state(self, batch: StateBatch, first: int) -> None:
        """The rows of `batch` from `first` on (the follower's fresh rows) as columns."""
        stamps = batch.stamp_ns[first:]
        x, y, theta = batch.x[first:], batch.y[first:], batch.theta[first:]
        self._poses("true", self.scene.truth, stamps, x, y, theta)
        for stamp, pose in zip(stamps, zip(x, y, theta, strict=True), strict=True):
            self.truth.add(stamp, pose)
            self._error(stamp)
        self.recording.columns(self.scene.wheels).extend(  # the columns of RobotScene.series()
            stamps, series=list(zip(batch.left_velocity[first:], batch.command_left[first:],
                                    batch.right_velocity[first:], batch.command_right[first:], strict=True)))
        drawn = [i for i in range(first, len(batch.tick)) if batch.tick[i] % WHEEL_EVERY_TICKS == 0]
        for joint, positions in zip(batch.joints, (batch.left_position, batch.right_position), strict=True):
            if joint in self.wheel_joints and drawn:
                self.recording.columns(self.scene.wheel(joint)).extend([batch.stamp_ns[i] for i in drawn],
                                                                       angle=[positions[i] for i in drawn])

    def _record_odometry(self, batch: OdometryBatch) -> None:
        """Odometry rows the follower has not given before, as columns."""
        if batch.pose_covariance:  # the newest, drawn at the next flush
            self.uncertainty = (batch.stamp_ns[-1], batch.x[-1], batch.y[-1], batch.pose_covariance[-1])
        self._poses("estimated", self.scene.estimate, batch.stamp_ns, batch.x, batch.y, batch.theta)
        for stamp, x, y, theta in zip(batch.stamp_ns, batch.x, batch.y, batch.theta, strict=True):
            self.odom.add(stamp, (x, y, theta))
            self._error(stamp)

    def on_estimate(self, name: str, batch: OdometryBatch) -> None:
        """An estimator of your own's rows (`estimate/<name>/batch`): its trajectory beside
        the odometry's, in the recording and the picture."""
        role = f"estimates/{name}"
        if role not in self.strips:
            self.strips[role], self.paths[role] = Columns(), DecimatedPath()
            self.rec.log(f"{self.scene.trajectory}/{role}", rr.LineStrips3D.from_fields(
                colors=[OWN_ESTIMATE_COLORS[len(self.estimate_ends) % len(OWN_ESTIMATE_COLORS)]],
                radii=[TRAJECTORY_RADIUS["estimated"]]), static=True)
            self.log.info("recording the estimate %r beside the odometry", name)
        if batch.stamp_ns:
            self.strips[role].extend(batch.stamp_ns, x=batch.x, y=batch.y)
            self.paths[role].extend(zip(batch.x, batch.y, strict=True))
            self.estimate_ends[name] = (batch.stamp_ns[-1], batch.x[-1], batch.y[-1])

    def estimates(self) -> dict[str, tuple[list[tuple[float, float]], float | None]]:
        """Per estimator of your own: its path, and how far its newest point is from the truth of that stamp."""
        found = {}
        for name, (stamp, x, y) in self.estimate_ends.items():
            truth = self.truth.values.get(stamp)
            found[name] = (self.paths[f"estimates/{name}"].points, None if truth is None else math.hypot(
                x - truth[0], y - truth[1]))
        return found

    def on_transform(self, m: Transform) -> None:
        """The estimate's frames as the odometry names them (its poses come in the batches)."""
        if (m.parent_frame, m.child_frame) != self.estimate_frames:
            self.estimate_frames = (m.parent_frame, m.child_frame)
            log_estimate_frames(self.rec, self.scene, *self.estimate_frames)

    def _error(self, stamp_ns: int) -> None:
        """Odometry against truth, once both poses of a stamp are in."""
        if stamp_ns not in self.truth or stamp_ns not in self.odom:
            return
        truth, odom = self.truth[stamp_ns], self.odom[stamp_ns]
        self.last_error = (stamp_ns, position_error(odom, truth), heading_error(odom, truth))
        self.recording.columns(self.scene.error).add(stamp_ns, series=self.last_error[1:])

    def on_status(self, m: ControllerStatus) -> None:
        self.recording.columns(f"{self.scene.controller}/queue_length").add(m.stamp_ns, scalars=m.queue_length)
        self.recording.columns(f"{self.scene.controller}/goals_done").add(m.stamp_ns, scalars=m.goals_done)
        self.mode = m.mode
        if m.current_action != self.last_action:
            self.last_action = m.current_action
            self.recording.set_time(m.stamp_ns)
            # Two lanes: the kind of action (coloured, see scene.ACTION_KINDS) and the action itself.
            self.rec.log(self.scene.action, rr.StateChange(state=[m.current_action.split()[0], m.current_action]))

    def on_marker(self, m: Marker) -> list[tuple[int, float, float]]:
        """The marker drawn; the figures of the laps it completed (lap, odometry error m,
        distance from the start m), for the recorder's log."""
        self.markers.append(m)
        self.recording.set_time(m.stamp_ns)
        root = self.scene.markers
        with_odom = [k for k in self.markers if k.odom is not None]
        self.rec.log(root, rr.Points3D(
            [(k.odom.x, k.odom.y, 0.02) for k in with_odom], colors=[MARKER_COLOR], radii=[0.04]))
        # The newest lap's markers labelled, with the mission's start and end (all of them
        # would be past the viewer's label limit).
        lap = max((leg[0] for leg in map(parse_leg_label, (k.label for k in self.markers)) if leg), default=None)
        this_lap = [k for k in with_odom if _lap_of(k) in (lap, None)]
        prefix = f"{self.scene.name} " if self.scene.frame_prefix else ""
        self.rec.log(f"{root}/this_lap", rr.Points3D(
            [(k.odom.x, k.odom.y, 0.03) for k in this_lap],
            labels=[prefix + (k.label or str(k.index)) for k in this_lap], colors=[MARKER_COLOR], radii=[0.05]))
        with_truth = [k for k in self.markers if k.truth is not None]
        self.rec.log(f"{root}/true", rr.Points3D(
            [(k.truth.x, k.truth.y, 0.02) for k in with_truth], colors=[self.scene.true_color], radii=[0.03]))
        laps = lap_figures(self.markers)
        new = laps[self.laps_logged:]
        for _lap_number, error, distance in new:
            self.rec.log(f"{self.scene.laps}/odometry_error_m", rr.Scalars(error))
            self.rec.log(f"{self.scene.laps}/distance_from_start_m", rr.Scalars(distance))
        self.laps_logged = len(laps)
        return new

    # -- batches ---------------------------------------------------------------------------

    def send(self, *, final: bool) -> None:
        """The trajectories' complete strips and the newest uncertainty (the columns go out
        with every track's, from the recorder)."""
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
        self.recording.set_time(stamp)
        self.rec.log(f"{self.scene.estimate}/uncertainty", rr.LineStrips3D(
            [strip], colors=[self.scene.estimated_color], radii=[0.004]))

    def _send_strips(self, role: str, points: Columns, *, final: bool) -> None:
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
            height = TRAJECTORY_HEIGHT.get(role, TRAJECTORY_HEIGHT["estimated"])
            strip = np.column_stack([np.concatenate([[previous[0]], xs]), np.concatenate([[previous[1]], ys]),
                                     np.full(len(xs) + 1, height)])
            strips.append(strip.astype(np.float32))
            ends.append(last[-1])
            previous = (xs[-1], ys[-1])
        self.strip_ends[role] = previous
        self.rec.send_columns(f"{self.scene.trajectory}/{role}",
                              indexes=self.recording.times(np.asarray(ends, dtype=np.int64)),
                              columns=rr.LineStrips3D.columns(strips=strips))


def _lap_of(marker: Marker) -> int | None:
    """The lap of a drive's marker, None for others (the mission's start and end)."""
    leg = parse_leg_label(marker.label)
    return leg[0] if leg else None
