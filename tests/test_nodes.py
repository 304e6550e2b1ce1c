"""Each node's logic in one process, driven message by message through the fake bus
(tests/fakes.py): no Zenoh, no other process, so a failure points at one function. The
integration tests run the same nodes as real processes."""

from __future__ import annotations

import threading

import msgspec
import pytest

from services.nodes.controller import ControllerService
from services.nodes.markers import MarkerService
from services.nodes.odometry import OdometryService
from services.nodes.sim.physics import Physics
from services.nodes.sim.robot import TrueRobot
from services.nodes.sim.service import Pacing, Simulator
from shared.contract.keys import Keys
from shared.contract.messages import (
    Clock,
    Goal,
    GoalsReply,
    GoalsRequest,
    GroundTruth,
    JointStates,
    Marker,
    MarkRequest,
    Odometry,
    ResetRequest,
    TickAck,
    WheelCommand,
)
from shared.contract.params import RobotParams
from shared.core.barrier import COMMAND_DUE
from shared.core.goal_executor import CLOSED_LOOP, GoalExecutor

from fakes import FakeBus

KEYS = Keys()
PERIOD_NS = 16_666_666  # 60 Hz
JOINTS = ["left_wheel_joint", "right_wheel_joint"]


@pytest.fixture
def bus() -> FakeBus:
    return FakeBus()


def joint_states(stamp_ns: int, left: float, right: float) -> JointStates:
    return JointStates(stamp_ns=stamp_ns, name=JOINTS, position=[left, right], velocity=[0.0, 0.0])


# -- controller --------------------------------------------------------------------------


def controller(bus: FakeBus, mode: str = "open-loop") -> ControllerService:
    executor = GoalExecutor(RobotParams().geometry, mode=mode)
    return ControllerService(bus, KEYS, threading.Event(), executor)


def tick(node: ControllerService, bus: FakeBus, k: int) -> None:
    bus.put(KEYS.clock, Clock(stamp_ns=k * PERIOD_NS, tick=k))
    node.handle_pending()
    node.after_event()


def test_controller_refuses_a_bad_batch_whole_and_queues_a_good_one(bus):
    node = controller(bus)
    bad = bus.query(KEYS.controller_goals, GoalsRequest(goals=[Goal(x=1.0, y=0.0), Goal(x=float("inf"), y=0.0)]))
    empty = bus.query(KEYS.controller_goals, GoalsRequest(goals=[]))
    good = bus.query(KEYS.controller_goals, GoalsRequest(goals=[Goal(x=0.15, y=0.0)]))
    node.handle_pending()
    assert bad.error == "goal 1: x must be finite, got inf; no goal was queued"
    assert empty.error == "no goals given"
    reply = good.answer(GoalsReply)
    assert (reply.accepted, reply.goals_total) == (1, 1)


def test_controller_drives_a_timed_goal_for_whole_ticks_then_marks_it(bus):
    node = controller(bus)
    marks: list[MarkRequest] = []
    bus.responders[KEYS.markers_mark] = lambda request: (marks.append(request), Marker(
        index=0, stamp_ns=request.stamp_ns, label=request.label, odom=None, truth=None))[1]
    bus.query(KEYS.controller_goals, GoalsRequest(goals=[Goal(x=0.15, y=0.0, label="leg")]))
    node.handle_pending()
    for k in range(70):
        tick(node, bus, k)
    # 0.15 m at 3 rad/s x 0.05 m = 1 s = 60 ticks, then stop; one command per tick, stamped.
    commands = bus.published[KEYS.cmd_wheels]
    assert [(round(c.left, 9), round(c.right, 9)) for c in commands] == [(3.0, 3.0)] * 60 + [(0.0, 0.0)] * 10
    assert [c.stamp_ns for c in commands] == [k * PERIOD_NS for k in range(70)]
    acks = bus.published[KEYS.lockstep_ack("controller")]
    assert [(a.stamp_ns, a.commanded) for a in acks] == [(k * PERIOD_NS, True) for k in range(70)]
    assert [(m.stamp_ns, m.label) for m in marks] == [(60 * PERIOD_NS, "leg")]


def test_controller_answers_a_repeated_tick_again_and_ignores_an_old_one(bus):
    node = controller(bus)
    for k in range(3):
        tick(node, bus, k)
    tick(node, bus, 2)  # the sim repeats the tick it is waiting on
    tick(node, bus, 1)  # an old tick: nothing
    assert [c.stamp_ns for c in bus.published[KEYS.cmd_wheels]] == [0, PERIOD_NS, 2 * PERIOD_NS, 2 * PERIOD_NS]
    assert [a.stamp_ns for a in bus.published[KEYS.lockstep_ack("controller")]][-2:] == [2 * PERIOD_NS] * 2


def test_closed_loop_controller_acts_on_the_previous_ticks_odometry_and_recovers_a_lost_one(bus):
    node = controller(bus, CLOSED_LOOP)
    bus.query(KEYS.controller_goals, GoalsRequest(goals=[Goal(x=1.0, y=0.0)]))
    node.handle_pending()
    odom = Odometry(stamp_ns=0, x=0.0, y=0.0, theta=0.0, quaternion=(0.0, 0.0, 0.0, 1.0), v=0.0, omega=0.0)
    bus.put(KEYS.odom, odom)
    tick(node, bus, 0)
    assert bus.last(KEYS.cmd_wheels).left > 0  # drives on the pose it has
    # Tick 1 needs tick 0's odometry, which the bus lost: the controller asks odom/pose.
    bus.responders[KEYS.odom_pose] = lambda _request: msgspec.structs.replace(odom, stamp_ns=0)
    node.odom = None
    node.recent_odom.clear()
    tick(node, bus, 1)
    assert len(bus.requests[KEYS.odom_pose]) == 1
    assert bus.last(KEYS.cmd_wheels).stamp_ns == PERIOD_NS


# -- odometry ----------------------------------------------------------------------------


def test_odometry_integrates_encoders_acks_every_sample_and_resets_at_the_next_one(bus):
    node = OdometryService(bus, KEYS, threading.Event(), RobotParams())
    early = bus.query(KEYS.odom_pose)
    node.handle_pending()
    assert early.error == "no joint_states received yet"
    bus.put(KEYS.joint_states, joint_states(0, 0.0, 0.0))  # the baseline
    bus.put(KEYS.joint_states, joint_states(PERIOD_NS, 2.0, 2.0))  # 2 rad x 0.05 m
    node.handle_pending()
    assert bus.last(KEYS.odom).x == pytest.approx(0.1)
    assert bus.last(KEYS.tf_odom_base_link).translation == pytest.approx((0.1, 0.0, 0.0))
    reset = bus.query(KEYS.odom_reset, ResetRequest(x=1.0, y=2.0, theta=0.5))
    node.handle_pending()
    assert (reset.answer(Odometry).x, reset.answer(Odometry).y) == (1.0, 2.0)
    bus.put(KEYS.joint_states, joint_states(2 * PERIOD_NS, 5.0, 5.0))  # the new baseline: no jump
    bus.put(KEYS.joint_states, joint_states(3 * PERIOD_NS, 6.0, 6.0))  # 0.05 m along 0.5 rad
    node.handle_pending()
    pose = bus.query(KEYS.odom_pose)
    node.handle_pending()
    latest = pose.answer(Odometry)
    assert (latest.x, latest.y) == pytest.approx((1.0 + 0.05 * 0.8775825619, 2.0 + 0.05 * 0.4794255386))
    assert [a.stamp_ns for a in bus.published[KEYS.lockstep_ack("odometry")]] == [k * PERIOD_NS for k in range(4)]


def test_odometry_counts_and_skips_bad_samples_but_still_acks_them(bus):
    node = OdometryService(bus, KEYS, threading.Event(), RobotParams())
    bus.put(KEYS.joint_states, JointStates(stamp_ns=0, name=["caster"], position=[0.0], velocity=[0.0]))
    bus.put(KEYS.joint_states, joint_states(PERIOD_NS, float("nan"), 0.0))
    bus.put_bytes(KEYS.joint_states, b"\x93junk")
    node.handle_pending()
    assert KEYS.odom not in bus.published
    assert len(bus.published[KEYS.lockstep_ack("odometry")]) == 2
    assert bus.malformed == {"joint_states (missing wheel joints)": 1, "joint_states (non-finite)": 1,
                             KEYS.joint_states: 1}


# -- markers -----------------------------------------------------------------------------


def test_a_mark_waits_for_both_poses_of_its_stamp_then_is_on_disk_before_the_reply(bus, tmp_path):
    path = tmp_path / "markers.jsonl"
    node = MarkerService(bus, KEYS, threading.Event(), path, [])
    first = bus.query(KEYS.markers_mark, MarkRequest(stamp_ns=5 * PERIOD_NS, label="corner"))
    node.handle_pending()
    node.after_event()
    assert not first.dropped and path.read_text() == ""  # no pose of that instant yet
    bus.put(KEYS.odom, Odometry(stamp_ns=5 * PERIOD_NS, x=1.0, y=0.0, theta=0.0, quaternion=(0, 0, 0, 1),
                                v=0.0, omega=0.0))
    bus.put(KEYS.ground_truth, GroundTruth(stamp_ns=5 * PERIOD_NS, x=1.001, y=0.0, theta=0.0, v=0.0, omega=0.0))
    node.handle_pending()
    node.after_event()
    marker = first.answer(Marker)
    assert (marker.index, marker.label, marker.odom.x, marker.truth.x) == (0, "corner", 1.0, 1.001)
    assert len(path.read_text().splitlines()) == 1
    assert bus.last(KEYS.marker_added) == marker
    latest = bus.query(KEYS.markers_mark, MarkRequest(label="again"))  # default: the latest stamp
    node.handle_pending()
    node.after_event()
    assert (latest.answer(Marker).index, latest.answer(Marker).stamp_ns) == (1, 5 * PERIOD_NS)


def test_a_pending_mark_is_recorded_when_the_service_stops(bus, tmp_path):
    node = MarkerService(bus, KEYS, threading.Event(), tmp_path / "markers.jsonl", [])
    bus.put(KEYS.odom, Odometry(stamp_ns=0, x=0.5, y=0.0, theta=0.0, quaternion=(0, 0, 0, 1), v=0.0, omega=0.0))
    pending = bus.query(KEYS.markers_mark, MarkRequest(stamp_ns=PERIOD_NS, label="last"))
    node.handle_pending()
    node.on_stop()
    marker = pending.answer(Marker)
    assert (marker.odom.x, marker.truth) == (0.5, None)  # the nearest earlier pose; no truth at all


# -- simulator ---------------------------------------------------------------------------


@pytest.fixture
def sim(bus):
    pacing = Pacing(lockstep=True, command_timeout_s=0.5)
    simulator = Simulator(bus, KEYS, threading.Event(), pacing, lambda: Physics(TrueRobot(), physics_hz=240.0))
    yield simulator
    simulator.physics.close()


def test_the_barrier_waits_for_each_participant_and_the_command_it_announced(bus, sim):
    bus.set_token(KEYS.lockstep_participant("controller"), True)
    bus.set_token(KEYS.lockstep_participant("odometry"), True)
    sim.handle_pending()
    stamp = sim.stamp_ns
    assert sim.barrier.waiting_for(stamp, sim.command_stamp_ns) == ["controller", "odometry"]
    bus.put(KEYS.lockstep_ack("odometry"), TickAck(stamp_ns=stamp, participant="odometry"))
    bus.put(KEYS.lockstep_ack("controller"), TickAck(stamp_ns=stamp, participant="controller", commanded=True))
    sim.handle_pending()
    assert sim.barrier.waiting_for(stamp, sim.command_stamp_ns) == [COMMAND_DUE]  # the ack overtook it
    bus.put(KEYS.cmd_wheels, WheelCommand(left=1.0, right=1.0, stamp_ns=stamp))
    sim.handle_pending()
    assert sim.barrier.waiting_for(stamp, sim.command_stamp_ns) == []
    bus.set_token(KEYS.lockstep_participant("odometry"), False)
    sim.handle_pending()
    assert list(sim.barrier.acked) == ["controller"]


def test_the_sim_stops_the_wheels_after_the_command_timeout_and_ignores_a_stale_command(bus, sim):
    bus.put(KEYS.cmd_wheels, WheelCommand(left=3.0, right=3.0, stamp_ns=sim.stamp_ns))
    sim.handle_pending()
    for _ in range(30):  # 0.5 s of sim time: still commanded
        sim.advance()
    assert bus.last(KEYS.ground_truth).v > 0.1
    bus.put(KEYS.cmd_wheels, WheelCommand(left=-3.0, right=-3.0, stamp_ns=0))  # unstamped: accepted
    bus.put(KEYS.cmd_wheels, WheelCommand(left=3.0, right=3.0, stamp_ns=sim.stamp_ns))
    bus.put(KEYS.cmd_wheels, WheelCommand(left=9.0, right=9.0, stamp_ns=sim.stamp_ns - PERIOD_NS))  # stale
    sim.handle_pending()
    assert (sim.command.left, sim.command.right) == (3.0, 3.0)
    for _ in range(60):  # no command for 1 s: stopped after 0.5 s
        sim.advance()
    assert (sim.command.left, sim.command.right) == (0.0, 0.0)
    assert abs(bus.last(KEYS.ground_truth).v) < 0.005
    ticks = [c.tick for c in bus.published[KEYS.clock]]
    assert ticks == list(range(1, 91))  # one state per tick advanced
