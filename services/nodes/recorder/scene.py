"""What the recording looks like: colours, the static world, the robots' bodies, the
series' names and units, and the default blueprint (the top-down 3D view and the run's
description beside four time-series views spanning the whole run)."""

from __future__ import annotations

import rerun as rr
import rerun.blueprint as rrb

from shared.contract.messages import SimInfo

TIMELINE = "sim_time"
TRUE_COLOR = (40, 180, 90)  # the truth is green everywhere: recording and picture
ESTIMATED_COLOR = (240, 140, 20)  # the estimate orange
MARKER_COLOR = (220, 30, 30)
COURSE_COLOR = (150, 150, 150)
BOX_COLOR = (200, 140, 60)
GROUND_COLOR = (225, 225, 220)
BODY_SIZE = (0.30, 0.26, 0.08)  # m, drawn around base_link (display only)
BODY_OFFSET = (-0.06, 0.0, 0.04)
ROLES = {"true": TRUE_COLOR, "estimated": ESTIMATED_COLOR}
ESTIMATE_LIFT = 0.03  # m the estimated body is drawn above the true one


def blueprint() -> rrb.Blueprint:
    history = rrb.VisibleTimeRanges([rrb.VisibleTimeRange(
        TIMELINE, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.cursor_relative())])
    top_down = rrb.Spatial3DView(
        name="course (top-down)", origin="world",
        overrides={"world/trajectory/true": history, "world/trajectory/estimated": history},
        eye_controls=rrb.EyeControls3D(position=(-1.45, 1.875, 9.0), look_target=(-1.45, 1.875, 0.0),
                                       eye_up=(0.0, 1.0, 0.0)),
    )
    # The plots show the whole run (data and x axis), not the seconds around the cursor.
    everything = dict(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())
    whole_run = rrb.VisibleTimeRange(TIMELINE, **everything)
    whole_axis = rrb.TimeAxis(view_range=rrb.TimeRange(**everything))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(top_down, rrb.TextDocumentView(name="this run", origin="description"), row_shares=[4, 1]),
            rrb.Vertical(
                rrb.TimeSeriesView(name="odometry position error (m)", origin="plots/error/position_m",
                                   time_ranges=whole_run, axis_x=whole_axis),
                rrb.TimeSeriesView(name="odometry heading error (rad)", origin="plots/error/heading_rad",
                                   time_ranges=whole_run, axis_x=whole_axis),
                rrb.TimeSeriesView(name="wheel speeds (rad/s)", origin="plots/wheels",
                                   time_ranges=whole_run, axis_x=whole_axis),
                rrb.TimeSeriesView(name="controller", origin="plots/controller",
                                   time_ranges=whole_run, axis_x=whole_axis),
            ),
            column_shares=[3, 2],
        ),
        # Open at the newest data (the end of a finished run: the whole course drawn),
        # on the sim's timeline.
        rrb.TimePanel(timeline=TIMELINE, play_state="following", state="collapsed"),
        collapse_panels=True,
    )


# Each series' name (with its unit) and colour, logged once.
SERIES = {
    "plots/error/position_m": ("odometry - truth, position (m)", ESTIMATED_COLOR),
    "plots/error/heading_rad": ("odometry - truth, heading (rad)", ESTIMATED_COLOR),
    "plots/wheels/left/measured": ("left measured (rad/s)", (30, 110, 200)),
    "plots/wheels/left/commanded": ("left commanded (rad/s)", (130, 180, 240)),
    "plots/wheels/right/measured": ("right measured (rad/s)", (200, 60, 60)),
    "plots/wheels/right/commanded": ("right commanded (rad/s)", (240, 150, 150)),
    "plots/controller/queue_length": ("actions queued", (120, 120, 120)),
    "plots/controller/goals_done": ("goals done", TRUE_COLOR),
}


def log_series_styles(rec: rr.RecordingStream) -> None:
    for entity, (name, color) in SERIES.items():
        rec.log(entity, rr.SeriesLines(names=[name], colors=[color]), static=True)


def log_robots(rec: rr.RecordingStream) -> None:
    """The true and the estimated robot's bodies, static: their poses move them."""
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    half = [s / 2 for s in BODY_SIZE]
    for role, color in ROLES.items():
        # The estimate as a wireframe a little above the truth: both stay visible where
        # they overlap (millimetres apart for most of a run).
        estimate = role == "estimated"
        center = (BODY_OFFSET[0], BODY_OFFSET[1], BODY_OFFSET[2] + (ESTIMATE_LIFT if estimate else 0.0))
        rec.log(f"world/robot/{role}/body", rr.Boxes3D(
            centers=[center], half_sizes=[half], colors=[color],
            fill_mode="majorwireframe" if estimate else "solid"), static=True)
        rec.log(f"world/robot/{role}/heading", rr.Arrows3D(origins=[(0, 0, 0.09)], vectors=[(0.25, 0, 0)],
                colors=[color]), static=True)
        # The trajectories' style, once: their strips arrive as columns without it.
        rec.log(f"world/trajectory/{role}", rr.LineStrips3D.from_fields(colors=[color], radii=[0.01]), static=True)


def log_world(rec: rr.RecordingStream, info: SimInfo) -> None:
    """The course, the boxes and the ground from the sim's `sim/info`, static."""
    corners = [(x, y, 0.002) for x, y in info.course]
    rec.log("world/course", rr.LineStrips3D([corners + corners[:1]], colors=[COURSE_COLOR], radii=[0.01]),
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
