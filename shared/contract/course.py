"""The seed's course, defined once: the legs of a lap, the corners they make, the boxes,
and where each robot of a fleet starts.

The seed's Part 4 starts at the origin facing +x and sends four "turn left 90 degrees,
then drive" goals per lap: (0, 3.75), (0, 2.9), (0, 3.75), (0, 2.9). That is a
counter-clockwise rectangle with corners (0, 0), (0, 3.75), (-2.9, 3.75), (-2.9, 0).
The boxes stand inside it, at least 0.6 m from the path.

Several robots share the course by starting at different corners, each facing along the
leg that ends there, and driving the same legs from there (the lap's legs rotated): they
all move the same way round, never less than a leg apart, so they do not meet in the
nominal case. The course has four corners, so at most four robots; on the open floor
each robot drives its own rectangle, side by side in lanes.
"""

from __future__ import annotations

import math
from typing import NamedTuple

from shared.contract.messages import Box, FloorPatch, Goal

LAP_LEGS: tuple[float, ...] = (3.75, 2.9, 3.75, 2.9)  # m, each after a 90-degree left turn
LAP_LENGTH = sum(LAP_LEGS)  # m


def _corners() -> list[tuple[float, float]]:
    corners, x, y, heading = [], 0.0, 0.0, 0.0
    for leg in LAP_LEGS:
        corners.append((x, y))
        heading += math.pi / 2
        x, y = round(x + leg * math.cos(heading), 9), round(y + leg * math.sin(heading), 9)
    return corners


COURSE_CORNERS: list[tuple[float, float]] = _corners()  # CCW, starting at the origin

BOXES: list[Box] = [
    Box(name="box_south", center=(-1.45, 0.90, 0.20), size=(0.6, 0.6, 0.4)),
    Box(name="box_middle", center=(-1.45, 1.875, 0.30), size=(0.6, 0.6, 0.6)),
    Box(name="box_north", center=(-1.45, 2.85, 0.20), size=(0.6, 0.6, 0.4)),
]


# Where the course's floor is unlike the rest (with `Realism.floor_patches`): a slippery
# patch where the robot from the origin turns at its first corner, a damp one along the
# second leg; and where a bump crosses the last leg (`Realism.bump`, its height). Only the
# boxes course has them: the open floor is for calibration.
FLOOR_PATCHES: list[FloorPatch] = [
    FloorPatch(name="slippery_corner", center=(0.0, 3.75, 0.0005), size=(0.8, 0.8, 0.001), friction=0.15),
    FloorPatch(name="damp_strip", center=(-1.45, 3.75, 0.0005), size=(1.0, 0.6, 0.001), friction=0.4),
]
BUMP_CENTER, BUMP_LENGTH = (-1.45, 0.0), 0.6  # m: across the last leg, between the boxes and the path's end


def floor_features(world: str, patches: bool, bump_height: float) -> list[FloorPatch]:
    """The patches and the bump a world gets (none on the open floor)."""
    if world != "boxes":
        return []
    features = list(FLOOR_PATCHES) if patches else []
    if bump_height > 0.0:
        features.append(FloorPatch(name="bump", center=(*BUMP_CENTER, bump_height / 2),
                                   size=(bump_footprint(bump_height), BUMP_LENGTH, bump_height), friction=1.0))
    return features


BUMP_RADIUS = 0.1  # m: the hump is a cylinder of this radius, sunk so that it stands `height` high


def bump_footprint(height: float) -> float:
    """The width along the path of a hump of `height` cut from a cylinder of BUMP_RADIUS."""
    return 2.0 * math.sqrt(BUMP_RADIUS**2 - (BUMP_RADIUS - height) ** 2)


# The worlds a sim can build: the seed's course around the boxes, and an open floor for
# calibration, where nothing but the ground can touch the robot.
WORLDS: dict[str, list[Box]] = {"boxes": BOXES, "open": []}
DEFAULT_WORLD = "boxes"


MAX_ROBOTS = {"boxes": len(LAP_LEGS), "open": 16}
LANE_SPACING = 4.4  # m between the rectangles of robots on the open floor (the course is 2.9 m wide)
LANES_PER_ROW = 8  # then a row further on: 16 lanes in one row would reach x = 66 m, off the 50 m floor
ROW_SPACING = 5.25  # m between rows of lanes (the course is 3.75 m long)
_CORNER_HEADINGS = (0.0, math.pi / 2, math.pi, -math.pi / 2)  # arriving at corner k, wrapped


class StartPose(NamedTuple):
    """Where a robot starts a mission and which leg of the lap it drives first."""

    x: float
    y: float
    theta: float
    first_leg: int  # 0-based: the lap's legs from this one on


def start_poses(world: str, robots: int) -> list[StartPose]:
    """The start of each of `robots` robots on `world` (the first at the origin): on the
    course the corners spread round it, on the open floor one lane each, LANES_PER_ROW to a row."""
    if not 1 <= robots <= MAX_ROBOTS[world]:
        raise ValueError(f"the {world} world has room for 1 to {MAX_ROBOTS[world]} robots, not {robots}"
                         + (" (one per corner; --world open has lanes for more)" if world == "boxes" else ""))
    if world == "open":
        return [StartPose((index % LANES_PER_ROW) * LANE_SPACING, (index // LANES_PER_ROW) * ROW_SPACING, 0.0, 0)
                for index in range(robots)]
    corners = [round(index * len(LAP_LEGS) / robots) for index in range(robots)]
    return [StartPose(*COURSE_CORNERS[k], _CORNER_HEADINGS[k], k) for k in corners]


def leg_label(lap: int, leg: int) -> str:
    return f"lap {lap} leg {leg}"


def parse_leg_label(label: str) -> tuple[int, int] | None:
    """(lap, leg) of a label made by `leg_label`, else None."""
    words = label.split()
    if len(words) == 4 and words[0] == "lap" and words[2] == "leg" and words[1].isdigit() and words[3].isdigit():
        return int(words[1]), int(words[3])
    return None


def lap_goals(laps: int, first_leg: int = 0) -> list[Goal]:
    """The seed's goals as poses in the robot frame: (0, leg, pi/2) = turn left, drive;
    from the lap's leg `first_leg` on (a robot that starts at another corner)."""
    legs = LAP_LEGS[first_leg:] + LAP_LEGS[:first_leg]
    return [
        Goal(x=0.0, y=leg, theta=math.pi / 2, label=leg_label(lap, leg_index))
        for lap in range(1, laps + 1)
        for leg_index, leg in enumerate(legs, 1)
    ]
