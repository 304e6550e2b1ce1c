"""`summary.json`, the figures of one mission: a typed record other tools read, so its
fields stay stable. Poses are {x, y, theta} in m and rad; times in s unless `_ns`."""

from __future__ import annotations

from pathlib import Path

import msgspec

from shared.contract.course import LAP_LEGS, LAP_LENGTH, parse_leg_label
from shared.contract.messages import Marker, Pose2D
from shared.core.figures import pose_error

SUMMARY_FILE = "summary.json"


class Instant(msgspec.Struct):
    """The true and the odometry pose at one tick."""

    stamp_ns: int
    true: Pose2D
    odom: Pose2D


class LapFigures(msgspec.Struct):
    lap: int
    sim_time_s: float  # since the mission's start
    true: Pose2D
    odom: Pose2D
    odom_error_m: float
    odom_heading_error_rad: float
    true_distance_from_start_m: float


class Closure(msgspec.Struct):
    true_distance_from_start_m: float
    true_heading_from_start_rad: float
    odom_error_m: float
    odom_heading_error_rad: float
    path_length_m: float
    true_distance_from_start_percent_of_path: float
    odom_error_percent_of_path: float


class MissionSummary(msgspec.Struct, omit_defaults=True):
    course: str
    laps: list[LapFigures]
    laps_requested: int
    mode: str
    initial: Instant
    final: Instant
    closure: Closure
    markers: int
    sim_time_s: float
    wall_time_s: float
    realtime_factor: float | None
    params: str | None = None  # the believed parameters, when the tool that ran it knows them
    robot: str | None = None  # its robot's name
    start_leg: int = 0  # the lap's leg it drove first (0: from the origin, as the seed; a fleet's robots differ)
    markers_missing: list[str] = msgspec.field(default_factory=list)  # drives the marker recorder never recorded


def missing_markers(summary: MissionSummary | FleetSummary) -> list[str]:
    """The drives of a mission with no marker, robot-qualified in a fleet: a mission with any
    is not whole (its summary keeps what there is) and ends in an error naming them."""
    if isinstance(summary, MissionSummary):
        return list(summary.markers_missing)
    return [f"{name}: {label}" for name, robot in summary.robots.items() for label in robot.markers_missing]


class FleetSummary(msgspec.Struct):
    """`summary.json` of a mission of several robots in one world: each robot's figures."""

    robots: dict[str, MissionSummary]
    sim_time_s: float  # the longest robot's
    wall_time_s: float
    realtime_factor: float | None


def _pose(p: Pose2D) -> tuple[float, float, float]:
    return p.x, p.y, p.theta


def summarise(laps: int, initial: Instant, final: Instant, markers: list[Marker], mode: str,
              wall_s: float) -> MissionSummary:
    """The figures of a boxes mission from its first and last instant and the markers
    recorded after each drive (one per leg; the last leg of a lap closes it)."""
    lap_rows = []
    for marker in markers:
        leg = parse_leg_label(marker.label)
        if leg is None or leg[1] != len(LAP_LEGS) or marker.odom is None or marker.truth is None:
            continue
        odom_error, heading_error = pose_error(_pose(marker.odom), _pose(marker.truth))
        from_start, _ = pose_error(_pose(marker.truth), _pose(initial.true))
        lap_rows.append(LapFigures(
            lap=leg[0], sim_time_s=(marker.stamp_ns - initial.stamp_ns) * 1e-9, true=marker.truth,
            odom=marker.odom, odom_error_m=odom_error, odom_heading_error_rad=heading_error,
            true_distance_from_start_m=from_start,
        ))
    sim_s = (final.stamp_ns - initial.stamp_ns) * 1e-9
    odom_error, odom_heading_error = pose_error(_pose(final.odom), _pose(final.true))
    true_from_start, true_heading_from_start = pose_error(_pose(final.true), _pose(initial.true))
    path = laps * LAP_LENGTH
    return MissionSummary(
        course="boxes",
        laps=lap_rows,
        laps_requested=laps,
        mode=mode,
        initial=initial,
        final=final,
        closure=Closure(
            true_distance_from_start_m=true_from_start,
            true_heading_from_start_rad=true_heading_from_start,
            odom_error_m=odom_error,
            odom_heading_error_rad=odom_heading_error,
            path_length_m=path,
            true_distance_from_start_percent_of_path=100.0 * true_from_start / path,
            odom_error_percent_of_path=100.0 * odom_error / path,
        ),
        markers=len(markers),
        sim_time_s=sim_s,
        wall_time_s=wall_s,
        realtime_factor=sim_s / wall_s if wall_s > 0 else None,
    )


def write_summary(summary: MissionSummary | FleetSummary, run_dir: Path) -> Path:
    run_dir.mkdir(parents=True, exist_ok=True)
    path = run_dir / SUMMARY_FILE
    try:
        path.write_bytes(msgspec.json.format(msgspec.json.encode(summary), indent=2) + b"\n")
    except OSError as exc:  # name the file (write_bytes does not): the caller says "disk full" in one line
        raise OSError(exc.errno, exc.strerror, str(path)) from exc
    return path
