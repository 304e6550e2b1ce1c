"""The wire contract: one msgspec Struct per message that crosses the mesh.

Every payload is a msgpack map (field name -> value), so any msgpack decoder can read
it without this package. Units are SI (m, s, rad, rad/s); frames follow REP-103
(x forward, y left, yaw counter-clockwise) and REP-105 (`odom` -> `base_link`).
Stamps are integer nanoseconds of *sim* time in `stamp_ns`; nothing here carries
wall-clock time except where a field says so.
"""

from __future__ import annotations

import bisect
import itertools
import math
import operator
from typing import Annotated

import msgspec

from shared.core.covariance import pose_covariance_6x6

# At most 2^63 - 1 (292 years of sim time): every receiver can hold a stamp in an int64.
StampNs = Annotated[int, msgspec.Meta(ge=0, le=2**63 - 1, description="sim time, integer nanoseconds")]

# Sizes every message is checked against as it is decoded (a message that breaks one is
# counted and skipped by the bus, never handed to a service): the largest batch the sim
# sends (`--batch 10000`), more than a history reply (6000 rows).
MAX_ROWS = 10_000
MAX_NAME = 64  # characters of a joint, contact, label or frame name
MAX_CONTACTS = 32  # bodies touching one robot at one tick
MAX_SEGMENTS = 10_000  # command segments in one promise (an open-loop promise has a few)
Rows = Annotated[list[float], msgspec.Meta(max_length=MAX_ROWS)]
StampRows = Annotated[list[StampNs], msgspec.Meta(max_length=MAX_ROWS)]
Name = Annotated[str, msgspec.Meta(max_length=MAX_NAME)]
Contacts = Annotated[list[Name], msgspec.Meta(max_length=MAX_CONTACTS)]


# Every message is checked as it is decoded, by every consumer: these run in C loops
# (map, attrgetter), not Python ones, as a 1-row state batch's checks took 4 of its 5 us.
_COLUMN_GETTERS: dict[tuple[str, ...], operator.attrgetter] = {}


def _same_length(message: msgspec.Struct, columns: tuple[str, ...]) -> None:
    """Raise ValueError (a ValidationError when decoding) unless every column has one length."""
    getter = _COLUMN_GETTERS.get(columns)
    if getter is None:
        getter = _COLUMN_GETTERS[columns] = operator.attrgetter(*columns)
    if len(set(map(len, getter(message)))) > 1:
        lengths = {name: len(getattr(message, name)) for name in columns}
        raise ValueError(f"columns differ in length: {lengths}")


def _ascending(stamps: list[int], what: str = "stamp_ns") -> None:
    if not all(map(operator.lt, stamps, itertools.islice(stamps, 1, None))):
        raise ValueError(f"{what} must ascend strictly")


class Message(msgspec.Struct, forbid_unknown_fields=False):
    """Base of every wire message: a msgpack map on the wire; unknown fields are ignored
    so that newer senders can add fields without breaking older receivers. A message is
    checked whole when it is built or decoded (`__post_init__`: columns that agree, sizes,
    order); `stream_problem` adds what a stream's sample must be beyond that."""

    def stream_problem(self) -> str | None:
        """Why this message, decoded from a stream (not a query reply), is no sample; None if it is."""
        return None


# --- streams published every control period by the simulator -------------------------


class Clock(Message):
    stamp_ns: StampNs
    tick: int = 0  # control tick counter since the sim started
    epoch: int = 0  # the sim run's identifier (see StateBatch)


class JointStates(Message):
    stamp_ns: StampNs
    name: Annotated[list[Name], msgspec.Meta(max_length=16)]
    position: list[float]  # rad, continuous (not wrapped)
    velocity: list[float]  # rad/s

    def __post_init__(self) -> None:
        _same_length(self, ("name", "position", "velocity"))


class GroundTruth(Message):
    """The simulator's true pose of `base_link` in the world frame."""

    stamp_ns: StampNs
    x: float
    y: float
    theta: float  # yaw, rad, wrapped to [-pi, pi]
    v: float  # forward speed along the robot's x axis, m/s
    omega: float  # yaw rate, rad/s
    contacts: Contacts = []  # what touches the robot at this instant, the ground aside (e.g. "box_south")


STATE_COLUMNS = ("stamp_ns", "tick", "left_position", "right_position", "left_velocity", "right_velocity", "x", "y",
                 "theta", "v", "omega", "command_left", "command_right", "contacts")
ODOMETRY_COLUMNS = ("stamp_ns", "x", "y", "theta", "v", "omega", "distance")


class StateBatch(Message):
    """Consecutive control ticks of the sim's state in columns (one row per tick): what
    `clock`, `joint_states` and `ground_truth` carry, for many ticks in one message. The
    sim publishes one every `--batch` ticks and always before it waits, so nobody waits
    for a tick that sits in an unsent batch. A row may repeat the newest stamp of an
    earlier batch (the sim publishes its current tick again for a late joiner): a
    consumer skips rows not newer than what it has."""

    stamp_ns: StampRows  # sim time of each row
    tick: Annotated[list[int], msgspec.Meta(max_length=MAX_ROWS)]
    joints: Annotated[list[Name], msgspec.Meta(min_length=2, max_length=2)]  # the two wheel joints, in the
    # order of the columns below
    left_position: Rows  # rad, continuous
    right_position: Rows
    left_velocity: Rows  # rad/s
    right_velocity: Rows
    x: Rows  # true pose of base_link in the world, m
    y: Rows
    theta: Rows  # rad, [-pi, pi)
    v: Rows  # m/s
    omega: Rows  # rad/s
    command_left: Rows  # the wheel rates applied over the step that starts at the row, rad/s
    command_right: Rows
    contacts: Annotated[list[Contacts], msgspec.Meta(max_length=MAX_ROWS)]  # what touched the robot at each
    # row, the ground aside
    # The sim run's identifier (its start, ns since the Unix epoch): a restarted sim
    # starts again at stamp 0 with its encoders at 0, so a consumer that sees another
    # epoch starts over instead of integrating the jump.
    epoch: int = 0

    def __post_init__(self) -> None:
        _same_length(self, STATE_COLUMNS)
        _ascending(self.stamp_ns)
        _ascending(self.tick, "tick")

    def stream_problem(self) -> str | None:
        return None if self.stamp_ns else "an empty batch"


class WheelCommand(Message):
    """Both wheels in one message, so they always start and stop together."""

    left: float  # rad/s
    right: float  # rad/s
    stamp_ns: StampNs = 0  # sim time the sender acted on


# --- odometry --------------------------------------------------------------------------


ODOM_FRAME, BASE_FRAME = "odom", "base_link"  # the odometry's frames, as in ROS (REP 105)


class Odometry(Message):
    stamp_ns: StampNs
    x: float
    y: float
    theta: float  # yaw, rad, wrapped to [-pi, pi)
    quaternion: tuple[float, float, float, float]  # (x, y, z, w) of the yaw rotation
    v: float
    omega: float
    distance: float = 0.0  # path length integrated since the last reset, m
    frame_id: str = ODOM_FRAME
    child_frame_id: str = BASE_FRAME
    # nav_msgs/Odometry's layout: 36 row-major entries over (x, y, z, roll, pitch, yaw) and
    # over (vx, vy, vz, wx, wy, wz); the planar robot leaves z, roll, pitch at zero. All
    # zero when the odometry's k_left = k_right = 0 (an ideal robot: no uncertainty modelled).
    pose_covariance: list[float] = []
    twist_covariance: list[float] = []

    def __post_init__(self) -> None:
        for name in ("pose_covariance", "twist_covariance"):
            if len(getattr(self, name)) not in (0, 36):
                raise ValueError(f"{name} has {len(getattr(self, name))} entries: 36 or none")


class OdometryState(Message):
    """All an odometry needs to continue exactly where another left off: the state after
    the newest row it integrated. Every `odom/batch` carries it, the services that keep
    the newest batch answer `odom/resume` with it, and `--checkpoint` writes it as JSON."""

    epoch: int  # the sim run the rows came from
    last_stamp_ns: int  # the newest row integrated (or skipped by a reset), -1 before any
    last_tick: int
    x: float
    y: float
    theta: float  # continuous (not wrapped)
    v: float
    omega: float
    distance: float
    baseline: tuple[int, float, float] | None  # stamp_ns, left, right encoder positions (rad)
    covariance: tuple[float, ...] = ()  # the pose covariance's six entries (PoseCovariance.pose), or none

    def __post_init__(self) -> None:
        if len(self.covariance) not in (0, 6):
            raise ValueError(f"covariance has {len(self.covariance)} entries: 6 or none")
        values = (self.x, self.y, self.theta, self.v, self.omega, self.distance, *self.covariance,
                  *(self.baseline[1:] if self.baseline else ()))
        if not all(map(math.isfinite, values)):
            raise ValueError("a value of the state is not finite")


class OdometryBatch(Message):
    """The odometry of one StateBatch's rows, in columns (see Odometry for the fields)."""

    stamp_ns: StampRows
    x: Rows
    y: Rows
    theta: Rows  # rad, [-pi, pi)
    v: Rows
    omega: Rows
    distance: Rows  # path length integrated since the last reset, m
    # Per row the (x, y, theta) covariance's entries xx, xy, xt, yy, yt, tt; empty when
    # none is modelled (k_left = k_right = 0).
    pose_covariance: Annotated[list[tuple[float, float, float, float, float, float]],
                               msgspec.Meta(max_length=MAX_ROWS)] = []
    # The odometry's state after the last row (after a reset, in a batch of no rows: the
    # reset's), for a restarted odometry to resume from (see OdometryState).
    resume: OdometryState | None = None

    def __post_init__(self) -> None:
        _same_length(self, ODOMETRY_COLUMNS)
        if self.pose_covariance and len(self.pose_covariance) != len(self.stamp_ns):
            raise ValueError(f"{len(self.pose_covariance)} covariance rows for {len(self.stamp_ns)} rows")
        _ascending(self.stamp_ns)

    def stream_problem(self) -> str | None:
        return None if self.stamp_ns or self.resume is not None else "an empty batch"


class Transform(Message):
    stamp_ns: StampNs
    parent_frame: str
    child_frame: str
    translation: tuple[float, float, float]
    rotation: tuple[float, float, float, float]  # (x, y, z, w)


class Pose2D(Message):
    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0


# --- simulator services ----------------------------------------------------------------


class Box(Message):
    name: str
    center: tuple[float, float, float]
    size: tuple[float, float, float]  # full extents, m


class FloorPatch(Message):
    """A part of the floor unlike the rest: a patch of other friction (a thin slab, its
    top 1 mm above the ground) or a bump (a low hump across the path)."""

    name: str
    center: tuple[float, float, float]
    size: tuple[float, float, float]  # full extents, m (a bump: its footprint and height)
    friction: float  # against the wheels' (PyBullet multiplies the two); the ground's is 1


class NominalRobot(Message):
    radius: float
    separation: float


class SimInfo(Message):
    robot: str
    physics_hz: float
    control_hz: float
    pacing: str
    realtime_factor: float
    command_timeout_s: float
    nominal: NominalRobot
    world: str  # "boxes" (the seed's course) or "open" (an empty floor)
    boxes: list[Box]
    course: list[tuple[float, float]]  # the corners of the seed's rectangle, CCW
    joints: list[str]
    robots: list[str] = []  # every robot of the world (this one among them)
    floor: list[FloorPatch] = []  # patches of other friction and bumps (the realism's)
    epoch: int = 0  # the sim run answering (see StateBatch.epoch)


class ResetRequest(Message):
    """Put the robot (sim) or the estimate (odometry) at this pose; default the origin."""

    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0
    fresh_physics: bool = False  # sim only: rebuild the physics world (encoders restart at 0)
    # odometry only: the reset applies from the first sample stamped after this (a
    # sample of this instant or before, arriving later, is ignored); None: at once
    after_stamp_ns: StampNs | None = None
    # sim only: a retry of a reset whose reply came late carries the same id, and the sim
    # applies it once (a fresh world built twice would undo the placing of the robots
    # reset in between); "" for a reset applied each time it is asked
    request_id: Name = ""


WORLD_LIMIT_M = 50.0  # |x|, |y| of a pose the robot or its odometry may be reset to


def reset_pose_problem(request: ResetRequest) -> str | None:
    """What is wrong with a reset pose (not finite, off the floor), or None."""
    if not all(math.isfinite(value) for value in (request.x, request.y, request.theta)):
        return f"reset pose must be finite, got ({request.x}, {request.y}, {request.theta})"
    if max(abs(request.x), abs(request.y)) > WORLD_LIMIT_M:
        return f"reset pose ({request.x:g}, {request.y:g}) is off the floor (|x|, |y| <= {WORLD_LIMIT_M:g} m)"
    return None


class ResetReply(Message):
    stamp_ns: StampNs
    x: float
    y: float
    theta: float


class ErrorReply(Message):
    error: str


class ServiceStats(Message):
    """What a service has received, skipped and missed, per key, since it started."""

    service: str
    received: dict[str, int]
    malformed: dict[str, int]
    missed: dict[str, int] = {}  # samples of a recovered stream lost for good (beyond the publisher's cache)
    published: dict[str, int] = {}  # what it has put, per key


# --- markers ---------------------------------------------------------------------------

MARK_POSES_WAIT_S = 10.0  # wall s the markers service waits for the poses of a mark's stamp (an odometry restarting)
MARK_REPLY_TIMEOUT_S = 15.0  # wall s a mark request waits for its reply: the wait above, and some


class MarkRequest(Message):
    stamp_ns: StampNs | None = None  # the sim time to mark; default: the latest known
    label: str = ""


class Marker(Message):
    index: int
    stamp_ns: StampNs
    label: str
    odom: Pose2D | None
    truth: Pose2D | None


class MarkerList(Message):
    markers: list[Marker]


# --- controller ------------------------------------------------------------------------


class Goal(Message):
    """A target in the robot's own frame at the moment the goal starts (seed Part 2)."""

    x: float  # m, ahead
    y: float  # m, to the left
    theta: float = 0.0  # final heading in the same frame, rad (counter-clockwise)
    label: str = ""  # carried into the marker recorded after the goal's drive


class GoalsRequest(Message):
    goals: list[Goal]
    start_stamp_ns: StampNs = 0  # do not start before this sim time (0: at once)


class GoalsReply(Message):
    accepted: int
    queue_length: int
    goals_total: int
    instance: int = 0  # the controller process's start (ns since the Unix epoch): a restart changes it


class ControllerStatus(Message):
    stamp_ns: StampNs
    mode: str
    queue_length: int  # actions still waiting, not counting the current one
    current_action: str  # "idle" or e.g. "FORWARD 2.50s @3.00rad/s"
    goals_done: int
    goals_total: int
    actions_done: int
    left: float  # the wheel command sent this tick, rad/s
    right: float
    instance: int = 0  # as in GoalsReply
    aborted: str = ""  # why the goals were dropped (e.g. a goal that made no progress against a box), else ""
    waiting_for: str = ""  # what a closed loop holds the world for (e.g. its odometry), else ""


# --- lockstep --------------------------------------------------------------------------


class CommandSegment(Message):
    """Wheel rates (rad/s) from `start_ns` of sim time until the next segment starts."""

    start_ns: StampNs
    left: float
    right: float


class Horizon(Message):
    """A lockstep participant's promise: nothing more will come from it for the ticks
    stamped before `until_ns` beyond what it has sent. The sim steps every tick stamped
    below the smallest live promise and waits only there. A commanding participant sends
    the wheel rates of those ticks with the promise (`commands`, stamped segments), so a
    promise and its commands always arrive together. The participant is named by the key
    it publishes on, never by the payload."""

    until_ns: StampNs
    commands: Annotated[list[CommandSegment], msgspec.Meta(max_length=MAX_SEGMENTS)] = []
    # "publish the state as soon as you reach this stamp": what the participant needs next
    # to decide further ahead (a closed-loop controller: the odometry one period on)
    wake_ns: StampNs | None = None
    # "I hold time still on purpose" (a mission setting a run up, or waiting for a restarted
    # controller): the sim waits for a pausing participant as long as it lives, not
    # `--lockstep-timeout`; a later promise without it ends the pause
    paused: bool = False

    def __post_init__(self) -> None:
        _ascending([segment.start_ns for segment in self.commands], "commands' start_ns")


# --- history: the recent batches of a stream, for a consumer that missed them -------------


class HistoryRequest(Message):
    """`sim/history`, `odom/history`: the rows stamped after `after_stamp_ns`, oldest
    first, at most `max_rows` (ask again after the last one for more); the reply is one
    batch of the stream's type, empty when there is nothing after."""

    after_stamp_ns: int = -1
    max_rows: int = 6000


BATCH_SCALARS = ("joints", "epoch")  # fields of a batch that are not columns, the same for its rows
# (`resume` is neither: the state after a batch's last row, not carried into a cut of its rows)


def batch_columns(batch_type: type[StateBatch | OdometryBatch]) -> tuple[str, ...]:
    return tuple(name for name in batch_type.__struct_fields__ if name not in (*BATCH_SCALARS, "resume"))


def rows_after(batches: list[StateBatch] | list[OdometryBatch], after_stamp_ns: int, max_rows: int):
    """One batch of the rows stamped after `after_stamp_ns` in `batches` (oldest first),
    at most `max_rows`, each stamp once; None if `batches` is empty."""
    if not batches:
        return None
    batch_type = type(batches[-1])
    columns = {name: [] for name in batch_columns(batch_type)}
    newest, room = after_stamp_ns, max_rows
    for batch in batches:
        start = bisect.bisect_right(batch.stamp_ns, newest)  # a batch's stamps ascend
        end = min(len(batch.stamp_ns), start + room)
        if start >= end:
            continue
        for name, values in columns.items():
            values.extend(getattr(batch, name)[start:end])
        newest, room = batch.stamp_ns[end - 1], room - (end - start)
        if not room:
            break
    scalars = {name: getattr(batches[-1], name) for name in BATCH_SCALARS if name in batch_type.__struct_fields__}
    return batch_type(**columns, **scalars)


def state_rows(batch: StateBatch) -> list[tuple[Clock, JointStates, GroundTruth]]:
    """The rows of a StateBatch as the per-tick messages they stand for."""
    return [
        (Clock(stamp_ns=stamp, tick=batch.tick[i]),
         JointStates(stamp_ns=stamp, name=batch.joints, position=[batch.left_position[i], batch.right_position[i]],
                     velocity=[batch.left_velocity[i], batch.right_velocity[i]]),
         GroundTruth(stamp_ns=stamp, x=batch.x[i], y=batch.y[i], theta=batch.theta[i], v=batch.v[i],
                     omega=batch.omega[i], contacts=batch.contacts[i]))
        for i, stamp in enumerate(batch.stamp_ns)
    ]


def odometry_rows(batch: OdometryBatch) -> list[Odometry]:
    """The rows of an OdometryBatch as Odometry messages."""
    return [
        Odometry(stamp_ns=stamp, x=batch.x[i], y=batch.y[i], theta=batch.theta[i],
                 quaternion=yaw_to_quaternion(batch.theta[i]), v=batch.v[i], omega=batch.omega[i],
                 distance=batch.distance[i],
                 pose_covariance=pose_covariance_6x6(batch.pose_covariance[i]) if batch.pose_covariance else [])
        for i, stamp in enumerate(batch.stamp_ns)
    ]


def yaw_to_quaternion(theta: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by `theta` about +z."""
    return (0.0, 0.0, math.sin(theta / 2.0), math.cos(theta / 2.0))

