"""The controller's brain, without I/O: a queue of goals turned into wheel rates per tick.

Open loop is the seed's method: each goal becomes timed actions (shared/inverse_kinematics)
run back to back, each for a whole number of control periods nearest its duration.

Closed loop steers on odometry: a goal's target pose is fixed in the odom frame when it
starts, chained to the previous goal's target within a batch ("global coordinates", as
the seed proposed), and each step runs until the odometry says it is done:
- rotate until the heading to the target point is within `heading_tolerance`,
- drive until the distance left along the line to the point is within
  `position_tolerance`, steering toward the point and slowing down near it,
- rotate until the final heading is within `heading_tolerance`.
Speeds never exceed the seed's (3.0 rad/s drive, 0.5 rad/s rotation wheel rates).
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass

from shared.core.inverse_kinematics import (
    DRIVE_WHEEL_SPEED,
    MIN_DISTANCE,
    ROTATE_WHEEL_SPEED,
    Action,
    Goal,
    action_wheel_rates,
    compose,
    goal_steps,
    plan_goal,
    relative_goal,
)
from shared.core.kinematics import WheelGeometry, twist_to_wheel_rates, wrap_angle

OPEN_LOOP = "open-loop"
CLOSED_LOOP = "closed-loop"
DEFAULT_CONTROL_PERIOD_TICKS = 6  # closed loop: 10 Hz over 60 Hz state (docs/results.md, by control period)
MODES = (OPEN_LOOP, CLOSED_LOOP)

Pose = tuple[float, float, float]


@dataclass(frozen=True)
class ClosedLoopGains:
    """How the closed loop steers (the open loop's duration gains are `k_f`, `k_r`)."""

    position_tolerance: float = 0.001  # m
    heading_tolerance: float = 0.001  # rad
    speed_gain: float = 2.0  # 1/s: v = gain * distance left, capped
    min_speed_fraction: float = 0.07  # of the cruise speed, so the last millimetres end
    turn_gain: float = 2.0  # 1/s: omega = gain * heading error, capped
    min_turn_fraction: float = 0.07  # of the rotation rate
    steer_gain: float = 3.0  # 1/s: heading correction while driving
    steer_horizon: float = 0.05  # m: no steering this close to the point

    def replaced(self, settings: dict[str, float]) -> ClosedLoopGains:
        """These gains with `settings` (name -> value) instead; ValueError naming the
        first that is unknown or out of its range (CLOSED_LOOP_GAIN_RANGES)."""
        for name, value in settings.items():
            if name not in CLOSED_LOOP_GAIN_RANGES:
                raise ValueError(f"no closed-loop gain {name!r} (gains: {', '.join(CLOSED_LOOP_GAIN_RANGES)})")
            low, high = CLOSED_LOOP_GAIN_RANGES[name]
            if not (math.isfinite(value) and low <= value < high):
                raise ValueError(f"closed-loop gain {name} = {value:g}: must be in [{low:g}, {high:g})")
        return dataclasses.replace(self, **settings)


# The ranges a gain may be set in, [low, high): past them a goal never ends (a tolerance finer than
# the stepping resolves, a fraction that is no floor) or the loop oscillates at 60 Hz.
CLOSED_LOOP_GAIN_RANGES: dict[str, tuple[float, float]] = {
    "position_tolerance": (1e-5, 0.1),
    "heading_tolerance": (1e-5, 0.1),
    "speed_gain": (0.1, 20.0),
    "min_speed_fraction": (0.0, 1.0),
    "turn_gain": (0.1, 20.0),
    "min_turn_fraction": (0.0, 1.0),
    "steer_gain": (0.0, 20.0),
    "steer_horizon": (0.0, 1.0),
}


@dataclass(frozen=True)
class Finished:
    """An action that ended on this tick (the controller marks after each FORWARD)."""

    kind: str
    label: str
    goal_index: int
    stamp_ns: int


@dataclass
class _QueuedGoal:
    goal: Goal
    index: int
    chained: bool  # start from the previous goal's target, not the current pose
    not_before_ns: int = 0  # sim time before which the goal does not start


@dataclass
class _Active:
    action: Action
    goal_index: int
    start_ns: int
    target: Pose | None = None  # closed loop: the goal's target pose in the odom frame
    heading: float | None = None  # closed loop: the heading this step turns to or drives along
    origin: tuple[float, float] | None = None  # closed loop FORWARD: where the drive started


class GoalExecutor:
    def __init__(
        self,
        geometry: WheelGeometry,
        *,
        k_f: float = 1.0,
        k_r: float = 1.0,
        mode: str = OPEN_LOOP,
        drive_wheel_speed: float = DRIVE_WHEEL_SPEED,
        rotate_wheel_speed: float = ROTATE_WHEEL_SPEED,
        gains: ClosedLoopGains = ClosedLoopGains(),
    ):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self.geometry = geometry
        self.k_f, self.k_r = k_f, k_r  # open-loop duration gains (seed Part 2)
        self.mode = mode
        self.drive_wheel_speed = drive_wheel_speed
        self.rotate_wheel_speed = rotate_wheel_speed
        self.gains = gains
        radius = (geometry.radius_left + geometry.radius_right) / 2.0
        self.cruise_speed = drive_wheel_speed * radius
        self.turn_rate = 2.0 * rotate_wheel_speed * radius / geometry.separation
        self._goals: deque[_QueuedGoal] = deque()
        self._actions: deque[Action] = deque()
        self._active: _Active | None = None
        self._goal_index = -1
        self._target: Pose | None = None  # closed loop: the current goal's target
        self._last_stamp: int | None = None
        self._period_ns = 0
        self.goals_total = 0
        self.goals_done = 0
        self.actions_done = 0

    # -- queue -------------------------------------------------------------------------

    def add_goals(self, goals: list[Goal], *, not_before_ns: int = 0) -> None:
        """Queue goals (already validated), to start no earlier than `not_before_ns` of sim
        time (so that when a request arrives does not matter). In closed loop a batch is
        one chained path."""
        for position, goal in enumerate(goals):
            chained = position > 0 or not self.idle
            self._goals.append(_QueuedGoal(goal, self.goals_total, chained, not_before_ns))
            self.goals_total += 1

    @property
    def idle(self) -> bool:
        return self._active is None and not self._actions and not self._goals

    @property
    def queue_length(self) -> int:
        """Actions and goals waiting behind the current action."""
        return len(self._actions) + len(self._goals)

    @property
    def current(self) -> str:
        return "idle" if self._active is None else self._active.action.describe()

    @property
    def current_goal(self) -> tuple[int, str] | None:
        """(index, label) of the goal being executed, None when idle."""
        return None if self._active is None else (self._active.goal_index, self._active.action.label)

    def remaining(self, pose: Pose) -> float | None:
        """Closed loop: how far the current goal still has to go from `pose`: the distance
        to its target plus the heading error as wheel travel (m); None when idle or in open
        loop (timed actions always end)."""
        if self.mode != CLOSED_LOOP or self._active is None:
            return None
        x, y, theta = pose
        tx, ty, ttheta = self._active.target
        return math.hypot(tx - x, ty - y) + abs(wrap_angle(ttheta - theta)) * self.geometry.separation / 2.0

    def abort(self) -> int:
        """Drop the current goal and every queued one; how many goals were dropped."""
        dropped = len({queued.index for queued in self._goals}) + (self._active is not None or bool(self._actions))
        self._goals.clear()
        self._actions.clear()
        self._active = None
        self._target = None
        return dropped

    # -- the tick ----------------------------------------------------------------------

    def step(self, stamp_ns: int, pose: Pose | None = None) -> tuple[float, float, list[Finished]]:
        """Wheel rates (left, right) for the control period starting at `stamp_ns`,
        and the actions that ended at this instant. `pose` (odom x, y, theta) is
        required in closed loop."""
        if self._last_stamp is not None and stamp_ns > self._last_stamp:
            self._period_ns = stamp_ns - self._last_stamp
        self._last_stamp = stamp_ns
        finished: list[Finished] = []
        while True:
            if self._active is None and not self._start_next(stamp_ns, pose):
                return 0.0, 0.0, finished
            rates = self._rates(stamp_ns, pose)
            if rates is not None:
                return rates[0], rates[1], finished
            finished.append(self._finish(stamp_ns))

    def _start_next(self, stamp_ns: int, pose: Pose | None) -> bool:
        while not self._actions:
            if not self._goals or self._goals[0].not_before_ns > stamp_ns:
                return False
            self._begin_goal(self._goals.popleft(), pose)
            if not self._actions:  # a goal with nothing to do is done at once
                self.goals_done += 1
        action = self._actions.popleft()
        self._active = _Active(action, self._goal_index, stamp_ns, target=self._target)
        return True

    def _begin_goal(self, queued: _QueuedGoal, pose: Pose | None) -> None:
        self._goal_index = queued.index
        goal = queued.goal
        if self.mode == OPEN_LOOP:
            self._actions.extend(plan_goal(
                goal, self.geometry, k_f=self.k_f, k_r=self.k_r,
                drive_wheel_speed=self.drive_wheel_speed, rotate_wheel_speed=self.rotate_wheel_speed,
                label=goal.label,
            ))
            return
        if pose is None:
            raise ValueError("closed loop needs the odometry pose")
        reference = self._target if queued.chained and self._target is not None else pose
        self._target = compose(reference, goal)
        # The same three steps as open loop, but measured from where the robot really
        # is (by odometry) against the fixed target.
        relative = relative_goal(pose, self._target)
        first, distance, last = goal_steps(relative)
        if distance >= MIN_DISTANCE:
            self._actions.append(Action("ROTATE", first, 0.0, 0.0, 0.0, goal.label))
            self._actions.append(Action("FORWARD", distance, 0.0, 0.0, 0.0, goal.label))
        self._actions.append(Action("ROTATE", last, 0.0, 0.0, 0.0, goal.label))

    def _finish(self, stamp_ns: int) -> Finished:
        active = self._active
        self._active = None
        self.actions_done += 1
        if not self._actions:
            self.goals_done += 1
        return Finished(active.action.kind, active.action.label, active.goal_index, stamp_ns)

    def _rates(self, stamp_ns: int, pose: Pose | None) -> tuple[float, float] | None:
        """Rates for the active action, or None when it is done at `stamp_ns`."""
        active = self._active
        if self.mode == OPEN_LOOP:
            elapsed = stamp_ns - active.start_ns
            # End on the tick nearest the planned duration (never a systematic extra tick).
            if elapsed + self._period_ns / 2 >= active.action.duration * 1e9:
                return None
            return action_wheel_rates(active.action, self.geometry)
        twist = self._closed_loop_twist(active, pose)
        return None if twist is None else twist_to_wheel_rates(self.geometry, *twist)

    def _closed_loop_twist(self, active: _Active, pose: Pose) -> tuple[float, float] | None:
        g = self.gains
        x, y, theta = pose
        tx, ty, ttheta = active.target
        if active.action.kind == "FORWARD":
            if active.origin is None:
                active.origin = (x, y)
                active.heading = math.atan2(ty - y, tx - x)
            # Distance left along the line from where the drive started to the point.
            along = (tx - x) * math.cos(active.heading) + (ty - y) * math.sin(active.heading)
            if along <= g.position_tolerance:
                return None
            v = min(self.cruise_speed, max(g.min_speed_fraction * self.cruise_speed, g.speed_gain * along))
            omega = 0.0
            if along > g.steer_horizon:
                error = wrap_angle(math.atan2(ty - y, tx - x) - theta)
                omega = max(-self.turn_rate, min(self.turn_rate, g.steer_gain * error))
            return v, omega
        if active.heading is None:
            is_first_turn = bool(self._actions) and self._actions[0].kind == "FORWARD"
            active.heading = math.atan2(ty - y, tx - x) if is_first_turn else ttheta
        error = wrap_angle(active.heading - theta)
        if abs(error) <= g.heading_tolerance:
            return None
        rate = min(self.turn_rate, max(g.min_turn_fraction * self.turn_rate, g.turn_gain * abs(error)))
        return 0.0, math.copysign(rate, error)

