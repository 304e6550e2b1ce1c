"""How far apart two poses (x m, y m, theta rad) are: the error figures every report uses."""

from __future__ import annotations

import math

from shared.core.kinematics import wrap_angle

Pose = tuple[float, float, float]


def position_error(a: Pose, b: Pose) -> float:
    """Distance between the positions, m."""
    return math.hypot(a[0] - b[0], a[1] - b[1])


def heading_error(a: Pose, b: Pose) -> float:
    """a's heading minus b's, wrapped to [-pi, pi), rad."""
    return wrap_angle(a[2] - b[2])


def pose_error(a: Pose, b: Pose) -> tuple[float, float]:
    """(distance m, absolute heading difference rad)."""
    return position_error(a, b), abs(heading_error(a, b))
