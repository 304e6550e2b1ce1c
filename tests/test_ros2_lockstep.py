"""The ROS 2 bridge's lockstep logic, without ROS: each tick's answer window, and when
`up` puts the bridge in the lockstep (the runs against real ROS nodes: tests/test_ros2.py)."""

from __future__ import annotations

import pytest

from services.nodes.ros2_bridge.answer_window import AnswerWindow
from services.tools.supervision import MeshOptions, ServiceMesh


def test_a_tick_waits_quiet_for_a_first_answer_then_more_after_each_within_the_bound():
    window = AnswerWindow(quiet_s=0.010, more_s=0.050, bound_s=0.100)
    window.open(16_666_667, now=1.0)
    assert window.close_due(1.009) is None and window.wait_s(1.009) == pytest.approx(0.001)
    assert window.close_due(1.010) == 16_666_667 and window.stamp_ns is None  # silence: the tick goes on
    window.open(33_333_333, now=2.0)
    assert window.answer(2.004)  # the left wheel
    assert window.answer(2.006)  # the right wheel: the window waits 50 ms after it
    assert window.close_due(2.055) is None and window.close_due(2.056) == 33_333_333
    window.open(50_000_000, now=3.0)
    for at in (3.004, 3.05, 3.09):  # answers one after the other: the bound ends the wait
        assert window.answer(at)
    assert window.close_due(3.0999) is None and window.close_due(3.1) == 50_000_000
    assert (window.answered, window.late, window.slowest_s) == (5, 0, pytest.approx(0.004))


def test_an_answer_that_came_after_its_window_is_late_even_when_looked_at_before_the_close():
    window = AnswerWindow(quiet_s=0.010, more_s=0.050, bound_s=1.0)
    window.open(16_666_667, now=1.0)
    assert window.due(1.02)
    assert not window.answer(1.015)  # reached the bridge 15 ms after its /clock: not this tick's
    assert window.close_due(1.02) == 16_666_667
    assert not window.answer(1.03)  # and between two windows
    assert (window.answered, window.late) == (0, 2)
    assert window.quiet_s == pytest.approx(0.06)  # the first waits from now on: twice the latest late one


def test_the_first_wait_grows_after_a_late_answer_only_and_never_past_the_bound():
    window = AnswerWindow(quiet_s=0.010, more_s=0.050, bound_s=0.100)
    window.open(16_666_667, now=1.0)
    assert window.answer(1.008) and window.quiet_s == 0.010  # slow, in time: no cost for it
    window.close_due(2.0)
    window.open(33_333_333, now=2.0)
    assert not window.answer(2.012) and window.quiet_s == pytest.approx(0.024)
    window.close_due(3.0)
    window.open(50_000_000, now=3.0)
    assert not window.answer(3.5) and window.quiet_s == 0.100


@pytest.mark.parametrize(("without", "lockstep", "expected"), [
    (["controller"], True, True), ([], True, False), (["controller"], False, False)])
def test_up_puts_the_bridge_in_the_lockstep_when_ros_drives(tmp_path, without, lockstep, expected):
    options = MeshOptions(robot="r", endpoint="tcp/127.0.0.1:7447", run_dir=tmp_path, ros2=True, without=without,
                          lockstep=lockstep)
    assert ("--lockstep" in ServiceMesh(options).service_commands()["ros2"]) is expected
