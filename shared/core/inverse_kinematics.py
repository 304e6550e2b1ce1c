"""The seed's inverse kinematics as pure functions: a goal becomes timed actions.

A goal (x, y, theta) is a pose in the robot's own frame when the goal starts:
1. rotate toward the point, by atan2(y, x) (a point behind the robot means a turn of
   up to pi, never a reverse drive),
2. drive the straight-line distance hypot(x, y) (the seed drove |x| or |y| only),
3. rotate to the final heading theta, by wrap(theta - atan2(y, x)).
The seed's own code rotated by theta *after* arriving; its laps used theta = 0 with
"turn left then drive" goals, which in pose terms are (0, 3.75, pi/2).

Open-loop durations follow the seed's equation (8):
    drive:  dt = d k_f / (w_drive r)         rotate:  dt = |angle| l k_r / (2 w_rotate r)
with w_drive = 3.0 rad/s and w_rotate = 0.5 rad/s by default. The wheel rates of an
action come from the believed geometry, so a calibrated robot with unequal wheels
still drives straight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

from shared.core.kinematics import WheelGeometry, twist_to_wheel_rates, wrap_angle

DRIVE_WHEEL_SPEED = 3.0  # rad/s, seed default
ROTATE_WHEEL_SPEED = 0.5  # rad/s, seed default
MIN_DISTANCE = 1e-4  # m: below this a drive is skipped
MIN_ANGLE = 1e-4  # rad: below this a rotation is skipped
MAX_GOAL_DISTANCE = 100.0  # m, per coordinate
MAX_GOAL_ANGLE = 4 * math.pi  # rad
MAX_LABEL_CHARS = 200


class Goal(Protocol):
    """A target pose in the robot's frame when the goal starts (the wire's `Goal` is one)."""

    x: float  # m, ahead
    y: float  # m, to the left
    theta: float  # final heading in the same frame, rad
    label: str


@dataclass(frozen=True)
class RelativeGoal:
    x: float
    y: float
    theta: float = 0.0
    label: str = ""


class GoalError(ValueError):
    """A goal that cannot be executed; the message says which and why."""


@dataclass(frozen=True)
class Action:
    kind: str  # "FORWARD" or "ROTATE"
    amount: float  # m (FORWARD, >= 0) or rad (ROTATE, signed, + = counter-clockwise)
    duration: float  # s of sim time, open loop
    v: float  # body speed while active, m/s
    omega: float  # body yaw rate while active, rad/s
    label: str = ""

    def describe(self) -> str:
        unit = "m" if self.kind == "FORWARD" else "rad"
        timed = f" {self.duration:.2f}s" if self.duration > 0 else ""  # closed loop has no duration
        return f"{self.kind} {self.amount:+.3f}{unit}{timed}"


def validate_goal(goal: Goal, index: int) -> None:
    values = {"x": goal.x, "y": goal.y, "theta": goal.theta}
    for name, value in values.items():
        if not math.isfinite(value):
            raise GoalError(f"goal {index}: {name} must be finite, got {value}")
    for name in ("x", "y"):
        if abs(values[name]) > MAX_GOAL_DISTANCE:
            raise GoalError(f"goal {index}: |{name}| = {abs(values[name]):g} m exceeds {MAX_GOAL_DISTANCE:g} m")
    if abs(goal.theta) > MAX_GOAL_ANGLE:
        raise GoalError(f"goal {index}: |theta| = {abs(goal.theta):g} rad exceeds {MAX_GOAL_ANGLE:g} rad")
    if len(goal.label) > MAX_LABEL_CHARS:
        raise GoalError(f"goal {index}: label of {len(goal.label)} characters; at most {MAX_LABEL_CHARS}")


def goal_steps(goal: Goal) -> tuple[float, float, float]:
    """(first rotation rad, distance m, last rotation rad) of a goal in the robot's frame."""
    distance = math.hypot(goal.x, goal.y)
    if distance < MIN_DISTANCE:
        return 0.0, 0.0, wrap_angle(goal.theta)
    bearing = math.atan2(goal.y, goal.x)
    return bearing, distance, wrap_angle(goal.theta - bearing)


def plan_goal(
    goal: Goal,
    geometry: WheelGeometry,
    *,
    k_f: float = 1.0,
    k_r: float = 1.0,
    drive_wheel_speed: float = DRIVE_WHEEL_SPEED,
    rotate_wheel_speed: float = ROTATE_WHEEL_SPEED,
    label: str = "",
) -> list[Action]:
    """The timed actions of one goal (seed Part 2), skipping steps too small to matter."""
    radius = (geometry.radius_left + geometry.radius_right) / 2.0
    v = drive_wheel_speed * radius
    omega = 2.0 * rotate_wheel_speed * radius / geometry.separation
    first, distance, last = goal_steps(goal)
    actions = []
    if abs(first) >= MIN_ANGLE:
        actions.append(_rotation(first, omega, geometry, k_r, label))
    if distance >= MIN_DISTANCE:
        actions.append(Action("FORWARD", distance, distance * k_f / v, v, 0.0, label))
    if abs(last) >= MIN_ANGLE:
        actions.append(_rotation(last, omega, geometry, k_r, label))
    return actions


def _rotation(angle: float, omega: float, geometry: WheelGeometry, k_r: float, label: str) -> Action:
    # dt = |angle| l k_r / (2 w r) == |angle| k_r / omega
    return Action("ROTATE", angle, abs(angle) * k_r / omega, 0.0, math.copysign(omega, angle), label)


def action_wheel_rates(action: Action, geometry: WheelGeometry) -> tuple[float, float]:
    return twist_to_wheel_rates(geometry, action.v, action.omega)


def compose(pose: tuple[float, float, float], goal: Goal) -> tuple[float, float, float]:
    """The goal pose, given in the frame of `pose`, expressed in the frame `pose` is in."""
    x, y, theta = pose
    c, s = math.cos(theta), math.sin(theta)
    return x + c * goal.x - s * goal.y, y + s * goal.x + c * goal.y, theta + goal.theta


def relative_goal(pose: tuple[float, float, float], target: tuple[float, float, float],
                  label: str = "") -> RelativeGoal:
    """`target` expressed in the frame of `pose` (the inverse of `compose`)."""
    x, y, theta = pose
    c, s = math.cos(theta), math.sin(theta)
    dx, dy = target[0] - x, target[1] - y
    return RelativeGoal(x=c * dx + s * dy, y=-s * dx + c * dy, theta=target[2] - theta, label=label)
