"""Every key of the mesh in one registry: its suffix under `wheelmesh/<robot>/`, what kind
of key it is, the message it carries (a query: its request and reply), the role that owns
it, and one line on what it is for. `wheelmesh contract` prints it (with each message's
JSON Schema); `tests/test_contract.py` holds `Keys`, the access rules, the MCAP
recorder's channels and docs/contract.md to it.

A `<...>` in a suffix stands for one chunk: a lockstep participant's name, a sim run's
epoch, a service's name.
"""

from __future__ import annotations

from dataclasses import dataclass

from shared.contract.messages import (
    Clock,
    ControllerStatus,
    GoalsReply,
    GoalsRequest,
    GroundTruth,
    HistoryRequest,
    Horizon,
    JointStates,
    Marker,
    MarkerList,
    MarkRequest,
    Message,
    Odometry,
    OdometryBatch,
    OdometryState,
    ResetReply,
    ResetRequest,
    ServiceStats,
    SimInfo,
    StateBatch,
    Transform,
    WheelCommand,
)

BATCH, NEWEST_ROW, STREAM, QUERY, TOKEN = "batch", "newest row", "stream", "query", "liveliness token"


@dataclass(frozen=True)
class Stream:
    suffix: str
    kind: str
    owner: str  # the role that publishes, answers or declares it ("<name>": any participant, under its own name)
    message: type[Message] | None  # what it carries; a query's reply; a token: none
    purpose: str
    request: type[Message] | None = None  # a query's request (None: an empty payload)
    recorded: bool = False  # `wheelmesh record` writes it


STREAMS: tuple[Stream, ...] = (
    Stream("state", BATCH, "sim", StateBatch, "every tick's state in columns: encoders, true pose, commands, contacts",
           recorded=True),
    Stream("clock", NEWEST_ROW, "sim", Clock, "the newest tick of each state batch: stamp, tick, epoch", recorded=True),
    Stream("joint_states", NEWEST_ROW, "sim", JointStates, "the newest tick's wheel joints", recorded=True),
    Stream("ground_truth", NEWEST_ROW, "sim", GroundTruth, "the newest tick's true pose and contacts", recorded=True),
    Stream("odom/batch", BATCH, "odometry", OdometryBatch,
           "the odometry of one state batch's rows, with the state a restart resumes from", recorded=True),
    Stream("estimate/<name>/batch", BATCH, "estimator", OdometryBatch,
           "an estimator of your own's rows in the odometry's columns: drawn by the Rerun recorder beside it"),
    Stream("odom", NEWEST_ROW, "odometry", Odometry, "the newest odometry row, with its covariance", recorded=True),
    Stream("tf/odom/base_link", NEWEST_ROW, "odometry", Transform, "odom -> base_link of the newest row",
           recorded=True),
    Stream("cmd/wheels", STREAM, "controller", WheelCommand,
           "wheel rates by hand (or from ROS): in force until a promise covers a tick", recorded=True),
    Stream("controller/status", STREAM, "controller", ControllerStatus, "the controller's state, on change",
           recorded=True),
    Stream("markers/added", STREAM, "markers", Marker, "each marker as it is recorded", recorded=True),
    Stream("@lockstep/state", BATCH, "sim", StateBatch,
           "the rows since the last `state` batch, as soon as a participant's wake stamp is reached: for the "
           "odometry and a closed loop; they come again in the next `state` batch"),
    Stream("@lockstep/odom", BATCH, "odometry", OdometryBatch,
           "the odometry of `@lockstep/state`'s rows, at once: for a closed loop; they come again in the next "
           "`odom/batch`"),
    Stream("@lockstep/horizon/<name>", STREAM, "<name>", Horizon,
           "a participant's promise: nothing more from it before until_ns, with the wheel rates of those ticks"),
    Stream("@lockstep/participants/<name>", TOKEN, "<name>", None, "a participant of the lockstep barrier"),
    Stream("sim/alive/<epoch>", TOKEN, "sim", None, "the running simulator (a second one is refused)"),
    Stream("sim/info", QUERY, "sim", SimInfo, "the world: rates, pacing, nominal geometry, boxes, course, robots"),
    Stream("sim/reset", QUERY, "sim", ResetReply, "put the robot at a pose (in a fresh world)", ResetRequest),
    Stream("sim/history", QUERY, "sim", StateBatch, "the state rows after a stamp (the last 600 s)", HistoryRequest),
    Stream("odom/reset", QUERY, "odometry", Odometry, "set the estimate, from a stamp on", ResetRequest),
    Stream("odom/pose", QUERY, "odometry", Odometry, "the latest odometry"),
    Stream("odom/history", QUERY, "odometry", OdometryBatch, "the odometry rows after a stamp", HistoryRequest),
    Stream("odom/resume", QUERY, "controller", OdometryState,
           "the newest odometry state a keeper has (the controller and the markers answer)"),
    Stream("markers/mark", QUERY, "markers", Marker, "record a marker at a stamp (default: the latest)", MarkRequest),
    Stream("markers", QUERY, "markers", MarkerList, "every marker"),
    Stream("controller/goals", QUERY, "controller", GoalsReply, "queue goals (none: ask what it has)", GoalsRequest),
    Stream("<service>/stats", QUERY, "<service>", ServiceStats, "what a service received, skipped and missed, per key"),
)
