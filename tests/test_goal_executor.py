"""The inverse kinematics and the goal executor, without any process or network.

Round numbers again: r = 0.05 m, l = 0.32 m, drive 3 rad/s (v = 0.15 m/s), rotation
0.5 rad/s (omega = 2 * 0.5 * 0.05 / 0.32 = 0.15625 rad/s).
"""

import dataclasses
import math
import re

import pytest

from shared.contract.messages import Goal
from shared.contract.params import RobotParams
from shared.core.goal_executor import CLOSED_LOOP, CLOSED_LOOP_GAIN_RANGES, ClosedLoopGains, GoalExecutor
from shared.core.inverse_kinematics import GoalError, goal_steps, plan_goal, validate_goal
from shared.core.kinematics import ArcOdometry, WheelGeometry, wheel_rates_to_twist

from conftest import run_cli

GEOMETRY = WheelGeometry(0.05, 0.05, 0.32)
V = 0.15
OMEGA = 0.15625
PERIOD_NS = 16_666_667


def kinds(actions):
    return [(a.kind, round(a.amount, 6)) for a in actions]


def test_target_on_the_x_axis_is_one_drive():
    actions = plan_goal(Goal(x=1.0, y=0.0), GEOMETRY)
    assert kinds(actions) == [("FORWARD", 1.0)]
    assert actions[0].duration == pytest.approx(1.0 / V)  # seed: dt = x / (w r)


def test_target_on_the_y_axis_turns_left_then_drives():
    actions = plan_goal(Goal(x=0.0, y=3.75, theta=math.pi / 2), GEOMETRY)
    assert kinds(actions) == [("ROTATE", round(math.pi / 2, 6)), ("FORWARD", 3.75)]
    # seed: dt = theta l / (2 w r) = (pi/2) 0.32 / (2 0.5 0.05) = 10.053 s
    assert actions[0].duration == pytest.approx(math.pi / 2 * 0.32 / (2 * 0.5 * 0.05))


def test_target_off_both_axes_drives_the_hypotenuse_not_x():
    actions = plan_goal(Goal(x=3.0, y=4.0, theta=math.atan2(4, 3)), GEOMETRY)
    assert kinds(actions) == [("ROTATE", round(math.atan2(4, 3), 6)), ("FORWARD", 5.0)]


@pytest.mark.parametrize(("x", "y", "bearing"), [
    (1.0, 1.0, math.pi / 4), (-1.0, 1.0, 3 * math.pi / 4), (-1.0, -1.0, -3 * math.pi / 4), (1.0, -1.0, -math.pi / 4),
])
def test_every_quadrant_turns_the_short_way_toward_the_point(x, y, bearing):
    first, distance, last = goal_steps(Goal(x=x, y=y, theta=0.0))
    assert first == pytest.approx(bearing)
    assert distance == pytest.approx(math.sqrt(2))
    assert last == pytest.approx(-bearing)  # back to the original heading


def test_target_straight_behind_turns_half_a_turn_and_drives_forward():
    first, distance, last = goal_steps(Goal(x=-2.0, y=0.0, theta=math.pi))
    assert abs(first) == pytest.approx(math.pi)
    assert distance == pytest.approx(2.0)
    assert last == pytest.approx(0.0, abs=1e-12)


def test_zero_distance_is_a_pure_rotation_with_negative_angles_clockwise():
    actions = plan_goal(Goal(x=0.0, y=0.0, theta=-math.pi / 2), GEOMETRY)
    assert kinds(actions) == [("ROTATE", round(-math.pi / 2, 6))]
    assert actions[0].v == 0.0 and actions[0].omega < 0  # in place, clockwise
    assert plan_goal(Goal(x=0.0, y=0.0, theta=0.0), GEOMETRY) == []


def test_gains_scale_the_durations_as_in_the_seed():
    plain = plan_goal(Goal(x=0.0, y=1.0, theta=math.pi / 2), GEOMETRY)
    tuned = plan_goal(Goal(x=0.0, y=1.0, theta=math.pi / 2), GEOMETRY, k_f=1.00802, k_r=0.97595)
    assert tuned[0].duration == pytest.approx(plain[0].duration * 0.97595)
    assert tuned[1].duration == pytest.approx(plain[1].duration * 1.00802)


@pytest.mark.parametrize(("goal", "message"), [
    (Goal(x=float("nan"), y=0.0), "goal 3: x must be finite"),
    (Goal(x=0.0, y=float("inf")), "goal 3: y must be finite"),
    (Goal(x=500.0, y=0.0), "goal 3: |x| = 500 m exceeds 100 m"),
    (Goal(x=0.0, y=0.0, theta=20.0), "goal 3: |theta| = 20 rad exceeds"),
])
def test_invalid_goals_are_refused_with_the_reason(goal, message):
    with pytest.raises(GoalError, match=message.replace("|", r"\|")):
        validate_goal(goal, 3)


def run_open_loop(executor, ticks):
    """Integrate the commanded twist exactly, tick by tick (an ideal robot)."""
    x = y = theta = 0.0
    finished = []
    for k in range(ticks):
        left, right, done = executor.step(k * PERIOD_NS)
        finished += done
        v, omega = wheel_rates_to_twist(GEOMETRY, left, right)
        dt = PERIOD_NS * 1e-9
        if abs(omega) < 1e-12:
            x, y = x + v * math.cos(theta) * dt, y + v * math.sin(theta) * dt
        else:
            x += v / omega * (math.sin(theta + omega * dt) - math.sin(theta))
            y -= v / omega * (math.cos(theta + omega * dt) - math.cos(theta))
            theta += omega * dt
    return (x, y, theta), finished


def test_open_loop_executor_runs_actions_back_to_back_on_whole_ticks():
    executor = GoalExecutor(RobotParams().geometry)
    executor.add_goals([Goal(x=0.0, y=1.5, theta=math.pi / 2, label="up")])
    pose, finished = run_open_loop(executor, 60 * 25)
    assert [f.kind for f in finished] == ["ROTATE", "FORWARD"]
    assert finished[-1].label == "up"
    assert executor.idle and executor.goals_done == 1
    # Rounding to whole 1/60 s ticks costs at most half a tick: 1.25 mm and 1.3 mrad.
    assert pose[0] == pytest.approx(0.0, abs=0.002)
    assert pose[1] == pytest.approx(1.5, abs=0.002)
    assert pose[2] == pytest.approx(math.pi / 2, abs=0.002)


def square_on_slow_wheels(gains: ClosedLoopGains | None = None) -> tuple[GoalExecutor, ArcOdometry, int]:
    """A 1 m square, CCW, closed loop, on wheels turning 2 % slower than commanded: the
    executor, its odometry and the ticks it took."""
    executor = GoalExecutor(RobotParams().geometry, mode=CLOSED_LOOP, gains=gains or ClosedLoopGains())
    executor.add_goals([Goal(x=0.0, y=1.0, theta=math.pi / 2)] * 4)
    odometry = ArcOdometry(GEOMETRY)
    left_angle = right_angle = 0.0
    odometry.update(0, 0.0, 0.0)
    for k in range(1, 60 * 200):
        if executor.idle:
            return executor, odometry, k
        left, right, _ = executor.step(k * PERIOD_NS, (odometry.x, odometry.y, odometry.theta))
        left_angle += 0.98 * left * PERIOD_NS * 1e-9
        right_angle += 0.98 * right * PERIOD_NS * 1e-9
        odometry.update(k * PERIOD_NS, left_angle, right_angle)
    return executor, odometry, 60 * 200


def test_closed_loop_gains_set_by_name_change_the_drive_within_their_ranges():
    """`controller --closed-loop-gain NAME=VALUE`: softer gains take longer and still end on
    every target; a name or value out of range is refused, naming it."""
    assert list(CLOSED_LOOP_GAIN_RANGES) == [f.name for f in dataclasses.fields(ClosedLoopGains)]
    for name, (low, high) in CLOSED_LOOP_GAIN_RANGES.items():
        assert low <= getattr(ClosedLoopGains(), name) < high, name  # the defaults are settable
    _, _, default_ticks = square_on_slow_wheels()
    soft = ClosedLoopGains().replaced({"speed_gain": 0.5, "turn_gain": 0.5})
    executor, odometry, soft_ticks = square_on_slow_wheels(soft)
    assert executor.idle and executor.goals_done == 4 and math.hypot(odometry.x, odometry.y) < 0.003
    assert soft_ticks > 1.2 * default_ticks
    for settings, message in (({"speed_gian": 1.0}, "no closed-loop gain 'speed_gian'"),
                              ({"speed_gain": 50.0}, "speed_gain = 50: must be in [0.1, 20)"),
                              ({"position_tolerance": math.nan}, "position_tolerance = nan")):
        with pytest.raises(ValueError, match=re.escape(message)):
            ClosedLoopGains().replaced(settings)


def test_a_bad_closed_loop_gain_flag_is_one_line():
    for setting, says in (("speed_gain", "expected NAME=VALUE"), ("speed_gain=50", "must be in [0.1, 20)"),
                          ("spin=1", "no closed-loop gain 'spin'")):
        result = run_cli("controller", "--mode", "closed-loop", "--closed-loop-gain", setting)
        assert result.returncode == 2 and result.stderr.count("\n") == 1 and says in result.stderr, result.stderr


def test_closed_loop_reaches_chained_targets_on_its_odometry():
    """A simulated robot whose wheels turn 2 % slower than commanded: open loop misses,
    closed loop still ends on every target, since it steers on the (exact) odometry."""
    executor, odometry, _ = square_on_slow_wheels()
    assert executor.idle and executor.goals_done == 4
    assert math.hypot(odometry.x, odometry.y) < 0.003
    assert math.remainder(odometry.theta, 2 * math.pi) == pytest.approx(0.0, abs=0.003)
