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

A fleet (several robots in one world) has the same per robot, under the robot's name
(`RobotScene.of_fleet`): `world/<robot>` the truth, `world/estimates/<robot>`,
`world/trajectory/<robot>/...`, `world/markers/<robot>`, `plots/error/<robot>`, ...; the
frames prefixed by the robot (`<robot>/odom`, `truth/<robot>/base_link`), colours per
robot (the truth in the robot's colour, its estimate a darker shade drawn on top).
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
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
FLOOR_COLOR = (120, 150, 200)  # patches of other friction, bumps
BODY_SIZE = (0.30, 0.26, 0.08)  # m, the estimate's wireframe around base_link
BODY_OFFSET = (-0.06, 0.0, 0.09)  # from base_link on the ground: the chassis sits on the axle
ESTIMATE_LIFT = 0.03  # m the estimate's body is drawn above the true one
# Where the two trajectories overlap (within a millimetre for a lap), the estimate is a
# thin line on top of a wide green one: both stay visible from above.
TRAJECTORY_RADIUS = {"true": 0.02, "estimated": 0.007}  # m
TRAJECTORY_HEIGHT = {"true": 0.004, "estimated": 0.012}  # m above the ground

WORLD_FRAME = "tf#/world"  # Rerun's implicit frame of the `world` entity
ACTION_KINDS = {"FORWARD": (30, 110, 200), "ROTATE": (200, 120, 30), "idle": (150, 150, 150)}
# A fleet's robots, in order: the truth in the robot's colour, the estimate darker on top.
FLEET_COLORS = ((40, 180, 90), (50, 110, 220), (200, 60, 170), (230, 150, 20), (20, 170, 190), (150, 90, 40),
                (120, 80, 200), (200, 40, 40))
WHEEL_COLORS = ((30, 110, 200), (130, 180, 240), (200, 60, 60), (240, 150, 150))


@dataclass(frozen=True)
class RobotScene:
    """Where one robot's entities and frames are in the recording, and its colours."""

    name: str
    truth: str  # the true robot (the URDF's root: "world/" + its name)
    estimate: str
    odom: str
    trajectory: str  # + "/true", "/estimated"
    markers: str
    error: str  # plots: position and heading error, two columns
    wheels: str
    laps: str
    controller: str
    action: str  # the controller's state timeline
    frame_prefix: str  # before the odometry's frame names ("" for one robot)
    truth_frame_prefix: str  # before the URDF's frame names
    true_color: tuple[int, int, int] = TRUE_COLOR
    estimated_color: tuple[int, int, int] = ESTIMATED_COLOR

    @classmethod
    def of_robot(cls, name: str) -> RobotScene:
        """The only robot of a recording: the paths above, truth green and estimate orange."""
        return cls(name, truth="world/robot", estimate="world/estimate", odom="world/odom",
                   trajectory="world/trajectory", markers="world/markers", error="plots/error", wheels="plots/wheels",
                   laps="plots/laps", controller="plots/controller", action="controller/action", frame_prefix="",
                   truth_frame_prefix="truth/")

    @classmethod
    def of_fleet(cls, name: str, index: int) -> RobotScene:
        color = FLEET_COLORS[index % len(FLEET_COLORS)]
        return cls(name, truth=f"world/{name}", estimate=f"world/estimates/{name}", odom=f"world/odom/{name}",
                   trajectory=f"world/trajectory/{name}", markers=f"world/markers/{name}", error=f"plots/error/{name}",
                   wheels=f"plots/wheels/{name}", laps=f"plots/laps/{name}", controller=f"plots/controller/{name}",
                   action=f"controller/action/{name}", frame_prefix=f"{name}/", truth_frame_prefix=f"truth/{name}/",
                   true_color=color, estimated_color=tuple(round(c * 0.55) for c in color))

    @property
    def urdf_name(self) -> str:
        return self.truth.removeprefix("world/")

    def wheel(self, joint: str) -> str:
        return f"{self.truth}/joints/{joint}"

    def series(self) -> dict[str, tuple[list[str], list[tuple[int, int, int]]]]:
        """Each series' names (with units) and colours. Series sampled together are the
        columns of one entity: a row per tick costs more than its values (row id, times)."""
        who = f"{self.name}: " if self.frame_prefix else ""
        return {
            self.error: ([f"{who}odometry - truth, position (m)", f"{who}odometry - truth, heading (rad)"],
                         [self.estimated_color, self.estimated_color]),
            self.wheels: ([f"{who}{side} {what} (rad/s)" for side in ("left", "right")
                           for what in ("measured", "commanded")], list(WHEEL_COLORS)),
            f"{self.controller}/queue_length": ([f"{who}actions queued"], [(120, 120, 120)]),
            f"{self.controller}/goals_done": ([f"{who}goals done"], [self.true_color]),
        }

    def lap_series(self) -> dict[str, tuple[str, tuple[int, int, int]]]:
        who = f"{self.name}: " if self.frame_prefix else ""
        return {
            f"{self.laps}/odometry_error_m": (f"{who}odometry error at the lap's end (m)", self.estimated_color),
            f"{self.laps}/distance_from_start_m": (f"{who}true robot's distance from its start (m)", self.true_color),
        }


def blueprint(scenes: list[RobotScene]) -> rrb.Blueprint:
    history = rrb.VisibleTimeRanges([rrb.VisibleTimeRange(
        TIMELINE, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative())])
    overrides = {}
    for scene in scenes:
        overrides |= {f"{scene.trajectory}/true": history, f"{scene.trajectory}/estimated": history,
                      f"{scene.truth}/collision_geometries": rrb.EntityBehavior(visible=False)}
    top_down = rrb.Spatial3DView(
        name="course (top-down)", origin="world", overrides=overrides,
        eye_controls=rrb.EyeControls3D(position=(-1.45, 1.875, 6.0), look_target=(-1.45, 1.875, 0.0),
                                       eye_up=(0.0, 1.0, 0.0)),
    )
    # The plots show the whole run (data and x axis), not the seconds around the cursor.
    everything = dict(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())
    whole_run = rrb.VisibleTimeRange(TIMELINE, **everything)
    whole_axis = rrb.TimeAxis(view_range=rrb.TimeRange(**everything))
    first, fleet = scenes[0], len(scenes) > 1

    def plot(name: str, origin: str, **kwargs) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(name=name, origin=origin, time_ranges=whole_run, axis_x=whole_axis, **kwargs)

    def every_robot(path: str) -> str:
        """A plot's origin: in a fleet the parent of the robots' entities."""
        return path.rsplit("/", 1)[0] if fleet else path

    def error_plot(name: str, column: int) -> rrb.TimeSeriesView:
        # Metres and radians are two columns of one entity (one row per tick, not two), each
        # plot shows one.
        visible = [i == column for i in range(2)]
        return plot(name, every_robot(first.error),
                    overrides={scene.error: rr.SeriesLines(visible_series=visible) for scene in scenes})

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(top_down, rrb.TextDocumentView(name="this run", origin="description"), row_shares=[4, 1]),
            rrb.Vertical(
                error_plot("odometry position error (m)", 0),
                error_plot("odometry heading error (rad)", 1),
                plot("at the end of each lap (m)", every_robot(first.laps)),
                plot("wheel speeds (rad/s)", every_robot(first.wheels)),
                rrb.Tabs(
                    rrb.StateTimelineView(name="controller action", origin=every_robot(first.action),
                                          time_ranges=whole_run,
                                          time_view=rrb.TimeAxis(view_range=rrb.TimeRange(
                                              start=rrb.TimeRangeBoundary.absolute(seconds=0.0),
                                              end=rrb.TimeRangeBoundary.cursor_relative()))),
                    plot("controller queue", every_robot(first.controller)),
                ),
            ),
            column_shares=[3, 2],
        ),
        # Open at the newest data (the end of a finished run: the whole course drawn),
        # on the sim's timeline.
        rrb.TimePanel(timeline=TIMELINE, play_state="following", state="collapsed"),
        collapse_panels=True,
    )


def log_styles(rec: rr.RecordingStream, scenes: list[RobotScene]) -> None:
    """Everything that does not depend on the sim: series, trajectories, the controller's states."""
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    for scene in scenes:
        for entity, (names, colors) in scene.series().items():
            rec.log(entity, rr.SeriesLines(names=names, colors=colors), static=True)
        for entity, (name, color) in scene.lap_series().items():
            rec.log(entity, rr.SeriesLines(names=[name], colors=[color]),
                    rr.SeriesPoints(names=[name], colors=[color], marker_sizes=[4.0]), static=True)
        for role, color in (("true", scene.true_color), ("estimated", scene.estimated_color)):
            # The trajectories' style, once: their strips arrive as columns without it.
            rec.log(f"{scene.trajectory}/{role}", rr.LineStrips3D.from_fields(
                colors=[color], radii=[TRAJECTORY_RADIUS[role]]), static=True)
        rec.log(scene.action, rr.StateConfiguration(values=list(ACTION_KINDS), colors=list(ACTION_KINDS.values())),
                static=True)


def log_estimate_frames(rec: rr.RecordingStream, scene: RobotScene, odom_frame: str, base_frame: str) -> None:
    """world -> odom -> base_link (names from the odometry's transform, prefixed in a
    fleet) and the estimate's body in base_link: a wireframe a little above the truth, so
    both stay visible where they overlap (millimetres apart for most of a run)."""
    odom_frame, base_frame = scene.frame_prefix + odom_frame, scene.frame_prefix + base_frame
    rec.log(scene.odom, rr.Transform3D(parent_frame=WORLD_FRAME, child_frame=odom_frame), static=True)
    rec.log(scene.estimate, rr.Transform3D.from_fields(parent_frame=odom_frame, child_frame=base_frame), static=True)
    half = [s / 2 for s in BODY_SIZE]
    center = (BODY_OFFSET[0], BODY_OFFSET[1], BODY_OFFSET[2] + ESTIMATE_LIFT)
    rec.log(f"{scene.estimate}/body", rr.Boxes3D(centers=[center], half_sizes=[half], colors=[scene.estimated_color],
            fill_mode="majorwireframe"), rr.CoordinateFrame(base_frame), static=True)
    rec.log(f"{scene.estimate}/heading", rr.Arrows3D(origins=[(0, 0, 0.15)], vectors=[(0.25, 0, 0)],
            colors=[scene.estimated_color]), rr.CoordinateFrame(base_frame), static=True)


def log_true_robot(rec: rr.RecordingStream, info: SimInfo, scene: RobotScene) -> dict[str, rr.urdf.UrdfJoint]:
    """The true robot from the sim's URDF (nominal geometry: the true one is the sim's
    secret), placed by its pose in the world; its wheel joints by name, to turn them."""
    urdf = robot_urdf(info.nominal.radius, info.nominal.radius, info.nominal.separation, name=scene.urdf_name,
                      body_rgba=" ".join(f"{c / 255:.3f}" for c in scene.true_color) + " 1")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "robot.urdf"
        path.write_text(urdf)
        # Rerun 0.41 escapes the slashes of a multi-part prefix: "world" + the robot's name.
        tree = rr.urdf.UrdfTree.from_file_path(path, "world", frame_prefix=scene.truth_frame_prefix)
    tree.log_urdf_to_recording(rec)
    root = f"{scene.truth_frame_prefix}{tree.root_link().name}"
    rec.log(scene.truth, rr.Transform3D.from_fields(parent_frame=WORLD_FRAME, child_frame=root), static=True)
    rec.log(f"{scene.truth}/heading", rr.Arrows3D(origins=[(0, 0, 0.1)], vectors=[(0.25, 0, 0)],
            colors=[scene.true_color]), rr.CoordinateFrame(root), static=True)
    joints = {}
    for name in info.joints:
        joint = tree.get_joint_by_name(name)
        if joint is None:
            continue
        joints[name] = joint
        frames = joint.compute_transform(0.0)
        rec.log(scene.wheel(name), rr.Transform3D.from_fields(parent_frame=frames.parent_frame,
                child_frame=frames.child_frame), static=True)
    return joints


def log_world(rec: rr.RecordingStream, info: SimInfo) -> None:
    """The course, the boxes and the ground from the sim's `sim/info`, static."""
    corners = [(x, y, 0.002) for x, y in info.course]
    rec.log("world/course", rr.LineStrips3D([corners + corners[:1]], colors=[COURSE_COLOR], radii=[0.006]),
            static=True)
    rec.log("world/boxes", rr.Boxes3D(
        centers=[b.center for b in info.boxes], half_sizes=[[s / 2 for s in b.size] for b in info.boxes],
        labels=[b.name for b in info.boxes], colors=[BOX_COLOR], fill_mode="solid"), static=True)
    if info.floor:  # patches of other friction and bumps (the sim's realism)
        rec.log("world/floor", rr.Boxes3D(
            centers=[p.center for p in info.floor], half_sizes=[[s / 2 for s in p.size] for p in info.floor],
            labels=[f"{p.name} (friction {p.friction:g})" if p.name != "bump" else f"bump {p.size[2] * 1000:g} mm"
                    for p in info.floor],
            colors=[FLOOR_COLOR], fill_mode="solid"), static=True)
    xs = [x for x, _ in info.course]
    ys = [y for _, y in info.course]
    centre = ((min(xs) + max(xs)) / 2, (min(ys) + max(ys)) / 2, -0.001)
    half = ((max(xs) - min(xs)) / 2 + 1.5, (max(ys) - min(ys)) / 2 + 1.5, 0.001)
    rec.log("world/ground", rr.Boxes3D(centers=[centre], half_sizes=[half], colors=[GROUND_COLOR],
            fill_mode="solid"), static=True)
