"""What the recording looks like: colours, the static world, the robots' bodies and
frames, the series' names and units, and the default blueprint (the top-down 3D view and
the run's description beside time series and the controller's state timeline, all
spanning the whole run).

Entities and frames (Rerun's transform frames; the estimate's follow the odometry's
`tf/odom/base_link`):
- `world/robot`: the true robot, drawn from the URDF the sim builds (with the nominal
  geometry), its frames `truth/base_link` and the wheels turning from the joint states;
- `world/odom` -> `world/estimate`: the frames `odom` and `base_link` (world -> odom is the
  identity: the odometry starts where the robot does), the estimate's body a wireframe;
- `world/trajectory/{true,estimated}`: one strip per second of sim time;
- `plots/...` the series, `controller/action` the state timeline, `description` the run.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import rerun as rr
import rerun.blueprint as rrb

from shared.contract.messages import SimInfo
from shared.contract.robot_model import robot_urdf

TIMELINE = "sim_time"
TICK_TIMELINE = "tick"  # the sim's control tick, beside its time
TRUE_COLOR = (40, 180, 90)  # the truth is green everywhere: recording and picture
ESTIMATED_COLOR = (240, 140, 20)  # the estimate orange
MARKER_COLOR = (220, 30, 30)
COURSE_COLOR = (150, 150, 150)
BOX_COLOR = (200, 140, 60)
GROUND_COLOR = (225, 225, 220)
BODY_SIZE = (0.30, 0.26, 0.08)  # m, the estimate's wireframe around base_link
BODY_OFFSET = (-0.06, 0.0, 0.09)  # from base_link on the ground: the chassis sits on the axle
ESTIMATE_LIFT = 0.03  # m the estimate's body is drawn above the true one
# Where the two trajectories overlap (within a millimetre for a lap), the estimate is a
# thin line on top of a wide green one: both stay visible from above.
TRAJECTORY_STYLE = {"true": (TRUE_COLOR, 0.02), "estimated": (ESTIMATED_COLOR, 0.007)}  # colour, radius m
TRAJECTORY_HEIGHT = {"true": 0.004, "estimated": 0.012}  # m above the ground

TRUTH_ENTITY, ESTIMATE_ENTITY, ODOM_ENTITY = "world/robot", "world/estimate", "world/odom"
TRUTH_FRAME_PREFIX = "truth/"  # the true robot's URDF frames: truth/base_link, truth/left_wheel, ...
WORLD_FRAME = "tf#/world"  # Rerun's implicit frame of the `world` entity
ACTION_ENTITY = "controller/action"
ACTION_KINDS = {"FORWARD": (30, 110, 200), "ROTATE": (200, 120, 30), "idle": (150, 150, 150)}


def blueprint() -> rrb.Blueprint:
    history = rrb.VisibleTimeRanges([rrb.VisibleTimeRange(
        TIMELINE, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative())])
    top_down = rrb.Spatial3DView(
        name="course (top-down)", origin="world",
        overrides={"world/trajectory/true": history, "world/trajectory/estimated": history,
                   f"{TRUTH_ENTITY}/collision_geometries": rrb.EntityBehavior(visible=False)},
        eye_controls=rrb.EyeControls3D(position=(-1.45, 1.875, 6.0), look_target=(-1.45, 1.875, 0.0),
                                       eye_up=(0.0, 1.0, 0.0)),
    )
    # The plots show the whole run (data and x axis), not the seconds around the cursor.
    everything = dict(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())
    whole_run = rrb.VisibleTimeRange(TIMELINE, **everything)
    whole_axis = rrb.TimeAxis(view_range=rrb.TimeRange(**everything))

    def plot(name: str, origin: str, **kwargs) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(name=name, origin=origin, time_ranges=whole_run, axis_x=whole_axis, **kwargs)

    def error_plot(name: str, column: int) -> rrb.TimeSeriesView:
        # Metres and radians are two columns of one entity (one row per tick, not two), each
        # plot shows one.
        visible = [i == column for i in range(len(SERIES[ERROR_ENTITY][0]))]
        return plot(name, ERROR_ENTITY, overrides={ERROR_ENTITY: rr.SeriesLines(visible_series=visible)})

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(top_down, rrb.TextDocumentView(name="this run", origin="description"), row_shares=[4, 1]),
            rrb.Vertical(
                error_plot("odometry position error (m)", 0),
                error_plot("odometry heading error (rad)", 1),
                plot("at the end of each lap (m)", "plots/laps"),
                plot("wheel speeds (rad/s)", WHEELS_ENTITY),
                rrb.Tabs(
                    rrb.StateTimelineView(name="controller action", origin=ACTION_ENTITY, time_ranges=whole_run,
                                          time_view=rrb.TimeAxis(view_range=rrb.TimeRange(
                                              start=rrb.TimeRangeBoundary.absolute(seconds=0.0),
                                              end=rrb.TimeRangeBoundary.cursor_relative()))),
                    plot("controller queue", "plots/controller"),
                ),
            ),
            column_shares=[3, 2],
        ),
        # Open at the newest data (the end of a finished run: the whole course drawn),
        # on the sim's timeline.
        rrb.TimePanel(timeline=TIMELINE, play_state="following", state="collapsed"),
        collapse_panels=True,
    )


# Each series' names (with units) and colours, logged once. Series sampled together are
# the columns of one entity: a row per tick costs more than its values (row id, times).
ERROR_ENTITY, WHEELS_ENTITY = "plots/error", "plots/wheels"
SERIES = {
    ERROR_ENTITY: (["odometry - truth, position (m)", "odometry - truth, heading (rad)"],
                   [ESTIMATED_COLOR, ESTIMATED_COLOR]),
    WHEELS_ENTITY: (["left measured (rad/s)", "left commanded (rad/s)", "right measured (rad/s)",
                     "right commanded (rad/s)"], [(30, 110, 200), (130, 180, 240), (200, 60, 60), (240, 150, 150)]),
    "plots/controller/queue_length": (["actions queued"], [(120, 120, 120)]),
    "plots/controller/goals_done": (["goals done"], [TRUE_COLOR]),
}
LAP_SERIES = {
    "plots/laps/odometry_error_m": ("odometry error at the lap's end (m)", ESTIMATED_COLOR),
    "plots/laps/distance_from_start_m": ("true robot's distance from its start (m)", TRUE_COLOR),
}


def log_styles(rec: rr.RecordingStream) -> None:
    """Everything that does not depend on the sim: series, trajectories, the controller's states."""
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    for entity, (names, colors) in SERIES.items():
        rec.log(entity, rr.SeriesLines(names=names, colors=colors), static=True)
    for entity, (name, color) in LAP_SERIES.items():
        rec.log(entity, rr.SeriesLines(names=[name], colors=[color]),
                rr.SeriesPoints(names=[name], colors=[color], marker_sizes=[4.0]), static=True)
    for role, (color, radius) in TRAJECTORY_STYLE.items():
        # The trajectories' style, once: their strips arrive as columns without it.
        rec.log(f"world/trajectory/{role}", rr.LineStrips3D.from_fields(colors=[color], radii=[radius]), static=True)
    rec.log(ACTION_ENTITY, rr.StateConfiguration(values=list(ACTION_KINDS), colors=list(ACTION_KINDS.values())),
            static=True)


def log_estimate_frames(rec: rr.RecordingStream, odom_frame: str, base_frame: str) -> None:
    """world -> odom -> base_link (names from the odometry's transform) and the estimate's
    body in base_link: a wireframe a little above the truth, so both stay visible where
    they overlap (millimetres apart for most of a run)."""
    rec.log(ODOM_ENTITY, rr.Transform3D(parent_frame=WORLD_FRAME, child_frame=odom_frame), static=True)
    rec.log(ESTIMATE_ENTITY, rr.Transform3D.from_fields(parent_frame=odom_frame, child_frame=base_frame), static=True)
    half = [s / 2 for s in BODY_SIZE]
    center = (BODY_OFFSET[0], BODY_OFFSET[1], BODY_OFFSET[2] + ESTIMATE_LIFT)
    rec.log(f"{ESTIMATE_ENTITY}/body", rr.Boxes3D(centers=[center], half_sizes=[half], colors=[ESTIMATED_COLOR],
            fill_mode="majorwireframe"), rr.CoordinateFrame(base_frame), static=True)
    rec.log(f"{ESTIMATE_ENTITY}/heading", rr.Arrows3D(origins=[(0, 0, 0.15)], vectors=[(0.25, 0, 0)],
            colors=[ESTIMATED_COLOR]), rr.CoordinateFrame(base_frame), static=True)


def log_true_robot(rec: rr.RecordingStream, info: SimInfo) -> dict[str, rr.urdf.UrdfJoint]:
    """The true robot from the sim's URDF (nominal geometry: the true one is the sim's
    secret), placed by its pose in the world; its wheel joints by name, to turn them."""
    urdf = robot_urdf(info.nominal.radius, info.nominal.radius, info.nominal.separation, name="robot",
                      body_rgba=" ".join(f"{c / 255:.3f}" for c in TRUE_COLOR) + " 1")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "robot.urdf"
        path.write_text(urdf)
        # Rerun 0.41 escapes the slashes of a multi-part prefix: "world" + the robot's name.
        tree = rr.urdf.UrdfTree.from_file_path(path, "world", frame_prefix=TRUTH_FRAME_PREFIX)
    tree.log_urdf_to_recording(rec)
    rec.log(TRUTH_ENTITY, rr.Transform3D.from_fields(parent_frame=WORLD_FRAME,
            child_frame=f"{TRUTH_FRAME_PREFIX}{tree.root_link().name}"), static=True)
    rec.log(f"{TRUTH_ENTITY}/heading", rr.Arrows3D(origins=[(0, 0, 0.1)], vectors=[(0.25, 0, 0)],
            colors=[TRUE_COLOR]), rr.CoordinateFrame(f"{TRUTH_FRAME_PREFIX}{tree.root_link().name}"), static=True)
    joints = {}
    for name in info.joints:
        joint = tree.get_joint_by_name(name)
        if joint is None:
            continue
        joints[name] = joint
        frames = joint.compute_transform(0.0)
        rec.log(wheel_entity(name), rr.Transform3D.from_fields(parent_frame=frames.parent_frame,
                child_frame=frames.child_frame), static=True)
    return joints


def wheel_entity(joint: str) -> str:
    return f"{TRUTH_ENTITY}/joints/{joint}"


def log_world(rec: rr.RecordingStream, info: SimInfo) -> None:
    """The course, the boxes and the ground from the sim's `sim/info`, static."""
    corners = [(x, y, 0.002) for x, y in info.course]
    rec.log("world/course", rr.LineStrips3D([corners + corners[:1]], colors=[COURSE_COLOR], radii=[0.006]),
            static=True)
    rec.log("world/boxes", rr.Boxes3D(
        centers=[b.center for b in info.boxes], half_sizes=[[s / 2 for s in b.size] for b in info.boxes],
        labels=[b.name for b in info.boxes], colors=[BOX_COLOR], fill_mode="solid"), static=True)
    xs = [x for x, _ in info.course]
    ys = [y for _, y in info.course]
    centre = ((min(xs) + max(xs)) / 2, (min(ys) + max(ys)) / 2, -0.001)
    half = ((max(xs) - min(xs)) / 2 + 1.5, (max(ys) - min(ys)) / 2 + 1.5, 0.001)
    rec.log("world/ground", rr.Boxes3D(centers=[centre], half_sizes=[half], colors=[GROUND_COLOR],
            fill_mode="solid"), static=True)
