"""The odometry math, checked against closed-form values (radius = separation = 1 where
that makes the expected value obvious, as ros2_controllers' odometry tests do)."""

import math

import pytest

from shared.core.kinematics import (
    ArcOdometry,
    EulerVelocityOdometry,
    WheelGeometry,
    integrate_arc,
    twist_to_wheel_rates,
    wheel_rates_to_twist,
    wrap_angle,
)

UNIT = WheelGeometry(radius_left=1.0, radius_right=1.0, separation=1.0)
TOL = 1e-9


def odometry_after(geometry, samples):
    odom = ArcOdometry(geometry)
    for stamp_ns, left, right in samples:
        odom.update(stamp_ns, left, right)
    return odom


def test_first_sample_only_sets_the_baseline():
    odom = ArcOdometry(UNIT)
    assert odom.update(0, 5.0, 7.0) is False  # encoders far from zero: no motion yet
    assert (odom.x, odom.y, odom.theta) == (0.0, 0.0, 0.0)
    assert odom.update(1_000_000_000, 6.0, 8.0) is True
    assert odom.x == pytest.approx(1.0, abs=TOL)  # 1 rad x 1 m on both wheels


def test_straight_line():
    odom = odometry_after(UNIT, [(0, 0.0, 0.0), (2_000_000_000, 2.0, 2.0)])
    assert (odom.x, odom.y, odom.theta) == pytest.approx((2.0, 0.0, 0.0), abs=TOL)
    assert odom.v == pytest.approx(1.0, abs=TOL)  # 2 m in 2 s
    assert odom.omega == pytest.approx(0.0, abs=TOL)


def test_pure_spin_turns_in_place():
    # right +pi/2 m, left -pi/2 m on a 1 m track: dtheta = (ds_r - ds_l) / b = pi
    odom = odometry_after(UNIT, [(0, 0.0, 0.0), (1_000_000_000, -math.pi / 2, math.pi / 2)])
    assert (odom.x, odom.y) == pytest.approx((0.0, 0.0), abs=TOL)
    assert odom.theta == pytest.approx(math.pi, abs=TOL)
    assert odom.omega == pytest.approx(math.pi, abs=TOL)
    assert odom.v == pytest.approx(0.0, abs=TOL)


def test_quarter_arc_ends_on_the_circle():
    # Turn radius R = 1 about a centre at (0, 1): left wheel on radius 0.5, right on 1.5.
    # A quarter turn: ds_l = 0.5*pi/2, ds_r = 1.5*pi/2 -> end at (1, 1), heading pi/2.
    odom = odometry_after(UNIT, [(0, 0.0, 0.0), (1_000_000_000, 0.25 * math.pi, 0.75 * math.pi)])
    assert (odom.x, odom.y, odom.theta) == pytest.approx((1.0, 1.0, math.pi / 2), abs=TOL)


def test_quarter_arc_in_many_small_steps_matches_one_step():
    steps = [(i * 10_000_000, 0.25 * math.pi * i / 100, 0.75 * math.pi * i / 100) for i in range(101)]
    odom = odometry_after(UNIT, steps)
    assert (odom.x, odom.y, odom.theta) == pytest.approx((1.0, 1.0, math.pi / 2), abs=TOL)


def test_asymmetric_radii():
    # r_l = 0.5, r_r = 1.5, b = 1: the same 1 rad on both wheels is the quarter-arc above
    # scaled: ds_l = 0.5, ds_r = 1.5 -> dtheta = 1 rad, distance 1 m, R = 1.
    geometry = WheelGeometry(radius_left=0.5, radius_right=1.5, separation=1.0)
    odom = odometry_after(geometry, [(0, 0.0, 0.0), (1_000_000_000, 1.0, 1.0)])
    assert odom.theta == pytest.approx(1.0, abs=TOL)
    assert (odom.x, odom.y) == pytest.approx((math.sin(1.0), 1.0 - math.cos(1.0)), abs=TOL)


def test_tiny_heading_change_takes_the_straight_step_without_dividing_by_zero():
    # dtheta = 1e-9 rad is below the arc threshold: straight step at the mid heading.
    odom = odometry_after(UNIT, [(0, 0.0, 0.0), (1_000, 1.0 - 5e-10, 1.0 + 5e-10)])
    assert odom.x == pytest.approx(1.0, abs=TOL)
    assert odom.y == pytest.approx(5e-10, abs=1e-12)  # sin(dtheta / 2) * 1 m
    assert odom.theta == pytest.approx(1e-9, abs=1e-15)


def test_zero_dt_repeat_moves_nothing_and_keeps_the_twist():
    odom = odometry_after(UNIT, [(0, 0.0, 0.0), (1_000_000_000, 1.0, 1.0), (1_000_000_000, 1.0, 1.0)])
    assert odom.x == pytest.approx(1.0, abs=TOL)
    assert odom.v == pytest.approx(1.0, abs=TOL)


def test_reset_sets_the_pose_and_a_new_baseline():
    odom = odometry_after(UNIT, [(0, 0.0, 0.0), (1, 1.0, 1.0)])
    odom.reset(2.0, 3.0, math.pi / 2)
    odom.update(2, 10.0, 10.0)  # baseline only
    odom.update(3, 11.0, 11.0)  # 1 m along +y
    assert (odom.x, odom.y, odom.theta) == pytest.approx((2.0, 4.0, math.pi / 2), abs=TOL)
    assert odom.distance == pytest.approx(1.0, abs=TOL)


def test_integrate_arc_full_circle_returns_home():
    assert integrate_arc(0.0, 0.0, 0.0, 2 * math.pi, 2 * math.pi) == pytest.approx((0.0, 0.0, 2 * math.pi), abs=TOL)


def test_wheel_rates_and_twist_are_inverse():
    geometry = WheelGeometry(radius_left=0.05, radius_right=0.05, separation=0.32)
    # seed: w = 1 rad/s on both wheels -> v = w r = 0.05 m/s
    assert wheel_rates_to_twist(geometry, 1.0, 1.0) == pytest.approx((0.05, 0.0))
    # seed: spin at w = 1 rad/s -> omega = 2 w r / l = 0.3125 rad/s
    assert wheel_rates_to_twist(geometry, -1.0, 1.0) == pytest.approx((0.0, 0.3125))
    assert twist_to_wheel_rates(geometry, 0.1, 0.5) == pytest.approx(
        ((0.1 - 0.5 * 0.16) / 0.05, (0.1 + 0.5 * 0.16) / 0.05)
    )


def test_seed_euler_method_on_a_straight_line_and_wrap():
    odom = EulerVelocityOdometry(UNIT)
    for _ in range(20):
        odom.step(0.05, 1.0, 1.0)  # 20 Hz for 1 s at 1 m/s
    assert (odom.x, odom.y, odom.theta) == pytest.approx((1.0, 0.0, 0.0), abs=TOL)
    odom.step(1.0, -2.0, 2.0)  # omega = 4 rad/s for 1 s -> wraps
    assert odom.theta == pytest.approx(wrap_angle(4.0), abs=TOL)
    assert -math.pi <= odom.theta < math.pi
