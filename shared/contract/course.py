"""The seed's course, defined once: the legs of a lap, the corners they make, the boxes.

The seed's Part 4 starts at the origin facing +x and sends four "turn left 90 degrees,
then drive" goals per lap: (0, 3.75), (0, 2.9), (0, 3.75), (0, 2.9). That is a
counter-clockwise rectangle with corners (0, 0), (0, 3.75), (-2.9, 3.75), (-2.9, 0).
The boxes stand inside it, at least 0.6 m from the path.
"""

from __future__ import annotations

import math

from shared.contract.messages import Box, Goal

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


# The worlds a sim can build: the seed's course around the boxes, and an open floor for
# calibration, where nothing but the ground can touch the robot.
WORLDS: dict[str, list[Box]] = {"boxes": BOXES, "open": []}
DEFAULT_WORLD = "boxes"


def leg_label(lap: int, leg: int) -> str:
    return f"lap {lap} leg {leg}"


def parse_leg_label(label: str) -> tuple[int, int] | None:
    """(lap, leg) of a label made by `leg_label`, else None."""
    words = label.split()
    if len(words) == 4 and words[0] == "lap" and words[2] == "leg" and words[1].isdigit() and words[3].isdigit():
        return int(words[1]), int(words[3])
    return None


def lap_goals(laps: int) -> list[Goal]:
    """The seed's goals as poses in the robot frame: (0, leg, pi/2) = turn left, drive."""
    return [
        Goal(x=0.0, y=leg, theta=math.pi / 2, label=leg_label(lap, leg_index))
        for lap in range(1, laps + 1)
        for leg_index, leg in enumerate(LAP_LEGS, 1)
    ]
