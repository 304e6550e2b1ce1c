"""Each node's logic in one process, driven message by message through the fake bus
(tests/fakes.py): no Zenoh, no other process, so a failure points at one function. The
integration tests run the same nodes as real processes."""

from __future__ import annotations

import contextlib
import math
import threading
import time

import msgspec
import pytest

from services.nodes import markers as markers_node
from services.nodes.controller import OPEN_LOOP_LOOKAHEAD_TICKS, ControllerService
from services.nodes.markers import MarkerService
from services.nodes.odometry import OdometryService
from services.nodes.ros2_bridge.service import BodyTwist, Ros2Bridge, WheelRate
from services.nodes.sim.physics import Physics
from services.nodes.sim.robot import TrueRobot
from services.nodes.sim.service import Pacing, Simulator
from shared.contract.keys import Keys
from shared.contract.messages import (
    CommandSegment,
    Goal,
    GoalsReply,
    GoalsRequest,
    HistoryRequest,
    Horizon,
    Marker,
    MarkRequest,
    NominalRobot,
    Odometry,
    OdometryBatch,
    OdometryState,
    ResetRequest,
    SimInfo,
    StateBatch,
    WheelCommand,
    rows_after,
)
from shared.contract.params import RobotParams
from shared.core.goal_executor import CLOSED_LOOP, GoalExecutor
from shared.core.kinematics import WheelGeometry, limited_wheel_rates
from shared.core.timebase import Timebase
from shared.mesh.bus import BoundedCounter

from fakes import FakeBus

KEYS = Keys()
TIMEBASE = Timebase()
JOINTS = ["left_wheel_joint", "right_wheel_joint"]


def stamp(tick: int) -> int:
    return TIMEBASE.tick_stamp_ns(tick)


def state(ticks: list[int], *, wheels: list[tuple[float, float]] | None = None,
          poses: list[tuple[float, float, float]] | None = None, contacts: list[str] | None = None,
          epoch: int = 0) -> StateBatch:
    n = len(ticks)
    wheels = wheels or [(0.0, 0.0)] * n
    poses = poses or [(0.0, 0.0, 0.0)] * n
    return StateBatch(
        stamp_ns=[stamp(t) for t in ticks], tick=ticks, joints=JOINTS,
        left_position=[w[0] for w in wheels], right_position=[w[1] for w in wheels],
        left_velocity=[0.0] * n, right_velocity=[0.0] * n,
        x=[p[0] for p in poses], y=[p[1] for p in poses], theta=[p[2] for p in poses],
        v=[0.0] * n, omega=[0.0] * n, command_left=[0.0] * n, command_right=[0.0] * n,
        contacts=[contacts or []] * n, epoch=epoch)


def odometry(ticks: list[int], x: float = 0.0) -> OdometryBatch:
    n = len(ticks)
    return OdometryBatch(stamp_ns=[stamp(t) for t in ticks], x=[x] * n, y=[0.0] * n, theta=[0.0] * n,
                         v=[0.0] * n, omega=[0.0] * n, distance=[0.0] * n)


@pytest.fixture
def bus() -> FakeBus:
    fake = FakeBus()
    fake.responders[KEYS.sim_info] = lambda _request: SimInfo(
        robot="diffbot", physics_hz=TIMEBASE.physics_hz, control_hz=TIMEBASE.control_hz, pacing="lockstep",
        realtime_factor=0.0, command_timeout_s=0.5, nominal=NominalRobot(radius=0.05, separation=0.32),
        world="boxes", boxes=[], course=[], joints=JOINTS)
    return fake


# -- controller --------------------------------------------------------------------------


def controller(bus: FakeBus, mode: str = "open-loop", control_period: int = 6) -> ControllerService:
    executor = GoalExecutor(RobotParams().geometry, mode=mode)
    return ControllerService(bus, KEYS, threading.Event(), executor, control_period=control_period)


def sim_at(node: ControllerService, bus: FakeBus, *ticks: int) -> None:
    """The sim publishes the state of `ticks` (one batch), the controller handles it."""
    bus.put(KEYS.state, state(list(ticks)))
    node.handle_pending()
    node.after_event()


def promises(bus: FakeBus) -> list[Horizon]:
    return bus.published[KEYS.lockstep_horizon("controller")]


def test_controller_refuses_a_bad_batch_whole_and_queues_a_good_one(bus):
    node = controller(bus)
    bad = bus.query(KEYS.controller_goals, GoalsRequest(goals=[Goal(x=1.0, y=0.0), Goal(x=float("inf"), y=0.0)]))
    empty = bus.query(KEYS.controller_goals, GoalsRequest(goals=[]))
    good = bus.query(KEYS.controller_goals, GoalsRequest(goals=[Goal(x=0.15, y=0.0)]))
    node.handle_pending()
    assert bad.error == "goal 1: x must be finite, got inf; no goal was queued"
    asked = empty.answer(GoalsReply)  # no goals: a question about what it has
    assert (asked.accepted, asked.goals_total, asked.instance) == (0, 0, node.instance)
    reply = good.answer(GoalsReply)
    assert (reply.accepted, reply.goals_total) == (1, 1)


def test_an_idle_controller_promises_one_tick_at_a_time(bus):
    node = controller(bus)
    for tick in range(3):
        sim_at(node, bus, tick)
    assert [(p.until_ns, [(c.start_ns, c.left, c.right) for c in p.commands]) for p in promises(bus)] == \
        [(stamp(t + 1), [(stamp(t), 0.0, 0.0)]) for t in range(3)]


def test_open_loop_promises_a_whole_timed_goal_at_once_and_marks_it_when_the_sim_gets_there(bus):
    node = controller(bus)
    marks: list[MarkRequest] = []
    bus.responders[KEYS.markers_mark] = lambda request: (marks.append(request), Marker(
        index=0, stamp_ns=request.stamp_ns, label=request.label, odom=None, truth=None))[1]
    bus.query(KEYS.controller_goals, GoalsRequest(goals=[Goal(x=0.15, y=0.0, label="leg")]))
    node.handle_pending()
    sim_at(node, bus, 0)
    # 0.15 m at 3 rad/s x 0.05 m = 1 s = 60 ticks, then stop: one promise, two segments.
    (promise,) = promises(bus)
    assert promise.until_ns == stamp(61)
    assert [(c.start_ns, round(c.left, 9), round(c.right, 9)) for c in promise.commands] == \
        [(stamp(0), 3.0, 3.0), (stamp(60), 0.0, 0.0)]
    sim_at(node, bus, *range(1, 31))
    assert marks == [] and len(promises(bus)) == 1  # the drive ends at tick 60: nothing is due yet
    sim_at(node, bus, *range(31, 62))  # the sim waits at tick 61, the first one not promised
    assert [(m.stamp_ns, m.label) for m in marks] == [(stamp(60), "leg")]
    assert len(promises(bus)) == 2 and promises(bus)[-1].until_ns == stamp(62)  # idle again: tick by tick


def test_an_open_loop_promise_reaches_at_most_the_lookahead(bus):
    node = controller(bus)
    bus.query(KEYS.controller_goals, GoalsRequest(goals=[Goal(x=100.0, y=0.0)]))  # 11 minutes of driving
    node.handle_pending()
    sim_at(node, bus, 0)
    assert promises(bus)[0].until_ns == stamp(OPEN_LOOP_LOOKAHEAD_TICKS)


def test_the_controller_sends_its_promise_again_when_the_sim_repeats_a_tick(bus):
    node = controller(bus)
    sim_at(node, bus, 0)
    sim_at(node, bus, 0)  # the sim still waits on tick 0's successor: it published tick 0 again
    assert [p.until_ns for p in promises(bus)] == [stamp(1), stamp(1)]


def test_closed_loop_decides_each_period_on_the_odometry_one_period_before_while_the_sim_steps(bus):
    node = controller(bus, CLOSED_LOOP, control_period=6)
    bus.query(KEYS.controller_goals, GoalsRequest(goals=[Goal(x=1.0, y=0.0)]))
    node.handle_pending()
    bus.put(KEYS.odom_batch, odometry([0]))
    sim_at(node, bus, 0)
    # [0, 6) on the newest pose (none older), and [6, 12) on tick 0's: two periods ahead.
    first, second = promises(bus)
    assert (first.until_ns, second.until_ns) == (stamp(6), stamp(12)) and first.commands[0].left > 0
    assert second.wake_ns == stamp(6)  # the odometry the next period needs: publish it at once
    # Tick 6's pose alone (`@lockstep/odom`, no `state`: the controller does not follow
    # the woken rows) says the sim is there: [12, 18) on it.
    bus.put(KEYS.lockstep_odom, odometry(list(range(1, 7))))
    node.handle_pending()
    node.after_event()
    assert promises(bus)[-1].until_ns == stamp(18)
    sim_at(node, bus, *range(1, 13))
    assert promises(bus)[-1].until_ns == stamp(18)  # [18, 24) needs tick 12's odometry: not there yet
    bus.put(KEYS.odom_batch, odometry(list(range(7, 13))))
    node.handle_pending()
    node.after_event()
    assert promises(bus)[-1].until_ns == stamp(24)


# -- odometry ----------------------------------------------------------------------------


def test_odometry_answers_each_batch_with_its_rows_and_resets_from_a_stamp_on(bus):
    node = OdometryService(bus, KEYS, threading.Event(), RobotParams())
    early = bus.query(KEYS.odom_pose)
    node.handle_pending()
    assert early.error == "no state received yet"
    bus.put(KEYS.state, state([0, 1], wheels=[(0.0, 0.0), (2.0, 2.0)]))  # baseline, then 2 rad x 0.05 m
    node.handle_pending()
    out = bus.last(KEYS.odom_batch)
    assert out.stamp_ns == [stamp(0), stamp(1)] and out.x == pytest.approx([0.0, 0.1])
    assert bus.last(KEYS.odom).x == pytest.approx(0.1)  # the newest row, also per tick
    assert bus.last(KEYS.tf_odom_base_link).translation == pytest.approx((0.1, 0.0, 0.0))
    bus.put(KEYS.state, state([1], wheels=[(2.0, 2.0)]))  # tick 1 published again: nothing new
    node.handle_pending()
    assert len(bus.published[KEYS.odom_batch]) == 1
    reset = bus.query(KEYS.odom_reset, ResetRequest(x=1.0, y=2.0, theta=0.5, after_stamp_ns=stamp(3)))
    node.handle_pending()
    assert (reset.answer(Odometry).x, reset.answer(Odometry).y) == (1.0, 2.0)
    # Tick 3 (from before the reset, arriving late) is ignored; tick 4 is the new baseline.
    bus.put(KEYS.state, state([2, 3, 4, 5], wheels=[(3.0, 3.0), (4.0, 4.0), (5.0, 5.0), (6.0, 6.0)]))
    node.handle_pending()
    out = bus.last(KEYS.odom_batch)
    assert out.stamp_ns == [stamp(4), stamp(5)]
    assert (out.x[-1], out.y[-1]) == pytest.approx((1.0 + 0.05 * 0.8775825619, 2.0 + 0.05 * 0.4794255386))


def test_a_reset_from_a_stamp_whose_later_rows_came_first_gives_the_pose_it_would_have_given_first():
    """A mission resets the odometry from the tick it holds the sim at; on a busy machine
    the sim can step on before the hold takes, and rows after that stamp reach the
    odometry before the reset does. They are integrated again from the reset's pose, so
    the pose is the same to the bit (a lockstep lap's start was a tick's motion short)."""
    wheels = [(0.0, 0.0), (1.0, 1.5), (1.3, 2.0), (2.0, 2.2), (2.5, 3.1)]
    poses = []
    for reset_first in (True, False):
        bus = FakeBus()
        node = OdometryService(bus, KEYS, threading.Event(), RobotParams())
        bus.put(KEYS.state, state([0, 1], wheels=wheels[:2]))
        node.handle_pending()
        reset = ResetRequest(x=1.0, y=2.0, theta=0.5, after_stamp_ns=stamp(1))
        if reset_first:
            bus.query(KEYS.odom_reset, reset)
            node.handle_pending()
        bus.put(KEYS.state, state([2, 3], wheels=wheels[2:4]))
        node.handle_pending()
        if not reset_first:
            bus.query(KEYS.odom_reset, reset)
            node.handle_pending()
        bus.put(KEYS.state, state([4], wheels=wheels[4:]))
        node.handle_pending()
        last = bus.last(KEYS.odom_batch)
        poses.append((last.stamp_ns[-1], last.x[-1], last.y[-1], last.theta[-1], last.distance[-1]))
    assert poses[0] == poses[1]
    assert poses[0][1:3] != (1.0, 2.0)  # it moved from the reset's pose


def test_odometry_answers_woken_rows_at_once_on_their_key_and_all_rows_at_batch_rate(bus):
    node = OdometryService(bus, KEYS, threading.Event(), RobotParams())
    wheels = [(0.1 * t, 0.12 * t) for t in range(8)]
    bus.put(KEYS.lockstep_state, state([0, 1, 2], wheels=wheels[:3]))
    node.handle_pending()
    bus.put(KEYS.lockstep_state, state([3, 4], wheels=wheels[3:5]))
    node.handle_pending()
    assert [b.stamp_ns for b in bus.published[KEYS.lockstep_odom]] == [[stamp(0), stamp(1), stamp(2)],
                                                                       [stamp(3), stamp(4)]]
    assert KEYS.odom_batch not in bus.published and KEYS.odom not in bus.published
    bus.put(KEYS.state, state(list(range(8)), wheels=wheels))  # the batch that carries them, and three more
    node.handle_pending()
    (batch,) = bus.published[KEYS.odom_batch]
    assert batch.stamp_ns == [stamp(t) for t in range(8)]
    assert batch.x[:5] == [x for b in bus.published[KEYS.lockstep_odom] for x in b.x]
    assert bus.last(KEYS.odom).stamp_ns == stamp(7) and batch.resume.last_tick == 7
    history = bus.query(KEYS.odom_history, HistoryRequest(after_stamp_ns=-1))
    node.handle_pending()
    node.reads.answer_pending()
    assert history.answer(OdometryBatch).stamp_ns == batch.stamp_ns  # each row once


def test_odometry_batches_its_woken_rows_apart_from_a_new_sim_runs(bus):
    node = OdometryService(bus, KEYS, threading.Event(), RobotParams())
    bus.put(KEYS.lockstep_state, state([0, 1, 2], epoch=1))
    node.handle_pending()
    restarted(bus, epoch=2)
    bus.put(KEYS.state, state([0, 1], epoch=2))  # the sim restarted: its stamps start again
    node.handle_pending()
    assert [b.stamp_ns for b in bus.published[KEYS.odom_batch]] == [[stamp(0), stamp(1), stamp(2)],
                                                                     [stamp(0), stamp(1)]]


def restarted(bus: FakeBus, *, epoch: int) -> None:
    """The sim restarted as run `epoch`: its token, and its sim/info says so."""
    info = bus.responders[KEYS.sim_info]
    bus.responders[KEYS.sim_info] = lambda request: msgspec.structs.replace(info(request), epoch=epoch)
    bus.set_token(KEYS.sim_alive(epoch), True)


def test_odometry_keeps_its_encoder_baseline_on_a_claim_of_a_new_epoch_no_simulator_answers_for(bus):
    node = OdometryService(bus, KEYS, threading.Event(), RobotParams())
    bus.put(KEYS.state, state([0, 1, 2], wheels=[(0.0, 0.0), (2.0, 2.0), (4.0, 4.0)]))
    node.handle_pending()
    bus.put(KEYS.state, state([0], epoch=9, wheels=[(0.0, 0.0)]))  # forged: time and encoders from zero
    node.handle_pending()
    bus.put(KEYS.state, state([3], wheels=[(6.0, 6.0)]))
    node.handle_pending()
    assert bus.malformed == {"state (unconfirmed epoch)": 1}
    assert bus.last(KEYS.odom_batch).distance[-1] == pytest.approx(0.3)  # 6 rad of 0.05 m wheels, no jump


def test_odometry_publishes_its_propagated_covariance_and_keeps_it_across_a_restart(bus, tmp_path):
    params = RobotParams(k_left=1e-6, k_right=1e-6)
    checkpoint = tmp_path / "odometry.checkpoint"
    node = OdometryService(bus, KEYS, threading.Event(), params, checkpoint_path=checkpoint)
    bus.put(KEYS.state, state([0, 1, 2, 3], wheels=[(0.0, 0.0), (2.0, 2.0), (4.0, 4.0), (6.0, 6.0)]))
    node.handle_pending()
    out = bus.last(KEYS.odom_batch)
    assert len(out.pose_covariance) == 4 and out.pose_covariance[0] == (0.0,) * 6  # the baseline: certain
    xx, xy, xt, yy, yt, tt = out.pose_covariance[-1]
    assert tt == pytest.approx(2 * 1e-6 * 0.3 / params.separation**2)  # 0.3 m straight: 2 k L / b^2
    assert xx == pytest.approx(1e-6 * 0.3 / 2) and yy > 0.0 and yt > 0.0
    odom = bus.last(KEYS.odom)
    assert odom.pose_covariance[0] == xx and odom.pose_covariance[35] == tt and odom.pose_covariance[5] == xt
    assert odom.twist_covariance[0] > 0.0 and len(odom.twist_covariance) == 36
    node.on_stop()  # writes the checkpoint
    restarted = OdometryService(FakeBus(), KEYS, threading.Event(), params,
                                resume=msgspec.json.decode(checkpoint.read_bytes(), type=OdometryState))
    restarted.bus.put(KEYS.state, state([3]))  # the checkpoint is taken up with the first batch
    restarted.handle_pending()
    assert restarted.odometry.covariance.pose == list(out.pose_covariance[-1])
    reset = bus.query(KEYS.odom_reset, ResetRequest(after_stamp_ns=stamp(3)))
    node.handle_pending()
    assert reset.answer(Odometry).pose_covariance == [0.0] * 36  # a reset pose is certain


def test_odometry_counts_and_skips_bad_rows(bus):
    OdometryService(bus, KEYS, threading.Event(), RobotParams())
    node = OdometryService(FakeBus(), KEYS, threading.Event(), RobotParams())
    node.bus.put(KEYS.state, state([0, 1], wheels=[(0.0, 0.0), (float("nan"), 0.0)]))
    node.bus.put_bytes(KEYS.state, b"\x93junk")
    node.handle_pending()
    assert node.bus.last(KEYS.odom_batch).stamp_ns == [stamp(0)]
    assert node.bus.malformed == {"state (non-finite wheel position)": 1, KEYS.state: 1}


# -- markers -----------------------------------------------------------------------------


def test_a_mark_waits_for_both_poses_of_its_stamp_then_is_on_disk_before_the_reply(bus, tmp_path):
    path = tmp_path / "markers.jsonl"
    node = MarkerService(bus, KEYS, threading.Event(), path, [])
    first = bus.query(KEYS.markers_mark, MarkRequest(stamp_ns=stamp(5), label="corner"))
    node.handle_pending()
    node.after_event()
    assert not first.dropped and path.read_text() == ""  # no pose of that instant yet
    bus.put(KEYS.odom_batch, odometry([4, 5], x=1.0))
    bus.put(KEYS.state, state([4, 5], poses=[(0.9, 0.0, 0.0), (1.001, 0.0, 0.0)]))
    node.handle_pending()
    node.after_event()
    marker = first.answer(Marker)
    assert (marker.index, marker.label, marker.odom.x, marker.truth.x) == (0, "corner", 1.0, 1.001)
    assert len(path.read_text().splitlines()) == 1
    assert bus.last(KEYS.marker_added) == marker
    latest = bus.query(KEYS.markers_mark, MarkRequest(label="again"))  # default: the latest stamp
    node.handle_pending()
    node.after_event()
    assert (latest.answer(Marker).index, latest.answer(Marker).stamp_ns) == (1, stamp(5))


def test_a_pending_mark_is_recorded_when_the_service_stops(bus, tmp_path):
    node = MarkerService(bus, KEYS, threading.Event(), tmp_path / "markers.jsonl", [])
    bus.put(KEYS.odom_batch, odometry([0], x=0.5))
    pending = bus.query(KEYS.markers_mark, MarkRequest(stamp_ns=stamp(1), label="last"))
    node.handle_pending()
    node.on_stop()
    marker = pending.answer(Marker)
    assert (marker.odom.x, marker.truth) == (0.5, None)  # the nearest earlier pose; no truth at all


def test_a_mark_now_before_any_pose_waits_for_the_first_then_one_line_after_its_wait(bus, tmp_path, monkeypatch):
    """A markers service just (re)started answers before its subscriptions have brought the
    streams' cached poses: a mark "now" then waits for the first pose instead of failing
    (a mission's first mark after the markers restarted did), and is refused with one line
    only when none comes."""
    node = MarkerService(bus, KEYS, threading.Event(), tmp_path / "markers.jsonl", [])
    early = bus.query(KEYS.markers_mark, MarkRequest(label="early"))
    node.handle_pending()
    node.after_event()
    assert not early.dropped  # waiting, not refused
    bus.put(KEYS.odom_batch, odometry([7], x=0.7))
    bus.put(KEYS.state, state([7], poses=[(0.75, 0.0, 0.0)]))
    node.handle_pending()
    node.after_event()
    marker = early.answer(Marker)
    assert (marker.stamp_ns, marker.odom.x, marker.truth.x) == (stamp(7), 0.7, 0.75)

    lonely = MarkerService(FakeBus(), KEYS, threading.Event(), tmp_path / "other.jsonl", [])
    refused = lonely.bus.query(KEYS.markers_mark, MarkRequest(label="nobody"))
    lonely.handle_pending()
    clock = time.monotonic() + markers_node.FIRST_POSE_WAIT_S + 0.1
    monkeypatch.setattr(markers_node.time, "monotonic", lambda: clock)
    lonely.after_event()
    assert refused.error == (f"no pose received within {markers_node.FIRST_POSE_WAIT_S:g} s: "
                               "is the simulator or the odometry running?")
    assert lonely.pending == []


# -- simulator ---------------------------------------------------------------------------


@pytest.fixture
def sim(bus):
    pacing = Pacing(lockstep=True, command_timeout_s=0.5, batch_ticks=30)
    simulator = Simulator(bus, KEYS, threading.Event(), pacing, lambda: Physics(TrueRobot(), physics_hz=240.0))
    yield simulator
    simulator.physics.close()


def run_to_the_promise(sim: Simulator, max_ticks: int = 1000) -> None:
    """What the sim's loop does in lockstep: step while every promise covers the tick."""
    for _ in range(max_ticks):
        sim.handle_pending()
        if sim.barrier.empty or sim.barrier.waiting_for(sim.stamp_ns):
            sim.flush()
            return
        sim.advance()
    raise AssertionError("the promise was never reached")


def test_the_sim_steps_to_the_smallest_promise_and_never_past_it(bus, sim):
    bus.set_token(KEYS.lockstep_participant("controller"), True)
    bus.set_token(KEYS.lockstep_participant("driver"), True)
    sim.handle_pending()
    assert sim.barrier.waiting_for(sim.stamp_ns) == ["controller", "driver"]
    bus.put(KEYS.lockstep_horizon("controller"), Horizon(until_ns=stamp(100)))
    bus.put(KEYS.lockstep_horizon("driver"), Horizon(until_ns=stamp(40) + 1))
    run_to_the_promise(sim)
    assert sim.tick == 41  # ticks 0..40 stepped: the driver's promise covered tick 40
    batches = bus.published[KEYS.state]
    # tick 0 for the newcomers, full batches, and the rest before waiting
    assert [len(b.tick) for b in batches] == [1, 1, 30, 11]
    assert batches[-1].tick[-1] == 41
    bus.put(KEYS.lockstep_horizon("stranger"), Horizon(until_ns=stamp(10**6)))  # not a participant
    bus.set_token(KEYS.lockstep_participant("driver"), False)
    run_to_the_promise(sim)
    assert sim.tick == 100


def test_a_closed_loops_rows_go_at_once_to_its_own_key_and_to_everyone_at_batch_rate(bus, sim):
    """A participant that asks to be woken (`wake_ns`) gets the rows on `@lockstep/state`
    when the sim reaches the stamp and before the sim waits on it alone, every row once
    and in order; `state` (every consumer's) carries them all at batch rate, or before a
    wait on anyone else."""
    bus.set_token(KEYS.lockstep_participant("controller"), True)
    bus.put(KEYS.lockstep_horizon("controller"), Horizon(until_ns=stamp(12), wake_ns=stamp(6)))
    run_to_the_promise_and_wait(sim)
    assert sim.tick == 12
    woken = bus.published[KEYS.lockstep_state]
    assert [b.tick for b in woken] == [list(range(1, 7)), list(range(7, 13))]
    assert [b.tick for b in bus.published[KEYS.state]] == [[0]]  # the newcomer's tick only
    bus.put(KEYS.lockstep_horizon("controller"), Horizon(until_ns=stamp(40), wake_ns=stamp(18)))
    run_to_the_promise_and_wait(sim)
    assert [b.tick for b in bus.published[KEYS.state]][1:] == [list(range(1, 31))]  # a full batch
    # The rows a full `state` batch carried after the wake go on `@lockstep/state` too, with
    # the next woken rows: in order on one key, the odometry never finds a gap to fetch.
    assert [b.tick for b in bus.published[KEYS.lockstep_state]][2:] == [list(range(13, 19)), list(range(19, 41))]
    assert sim.robots[0].history.answer(HistoryRequest(after_stamp_ns=-1, max_rows=100)).tick == list(range(41))
    bus.set_token(KEYS.lockstep_participant("driver"), True)  # no wake: it follows `state`
    bus.put(KEYS.lockstep_horizon("controller"), Horizon(until_ns=stamp(50), wake_ns=stamp(45)))
    bus.put(KEYS.lockstep_horizon("driver"), Horizon(until_ns=stamp(44)))
    run_to_the_promise_and_wait(sim)
    assert sim.tick == 44 and bus.published[KEYS.state][-1].tick[-1] == 44
    # The closed loop gone idle (a promise without a wake) follows `state` again: a wait on
    # it alone flushes the rows there.
    bus.set_token(KEYS.lockstep_participant("driver"), False)
    bus.put(KEYS.lockstep_horizon("controller"), Horizon(until_ns=stamp(52)))
    run_to_the_promise_and_wait(sim)
    assert sim.tick == 52 and bus.published[KEYS.state][-1].tick[-1] == 52


def run_to_the_promise_and_wait(sim: Simulator) -> None:
    """`run_to_the_promise`, then what goes out as the sim starts to wait."""
    for _ in range(1000):
        sim.handle_pending()
        late = sim.barrier.waiting_for(sim.stamp_ns)
        if late:
            sim.before_waiting(late)
            return
        sim.advance()
    raise AssertionError("the promise was never reached")


def test_the_sim_applies_the_promised_rates_by_stamp(bus, sim):
    bus.set_token(KEYS.lockstep_participant("controller"), True)
    bus.put(KEYS.lockstep_horizon("controller"), Horizon(until_ns=stamp(60), commands=[
        CommandSegment(start_ns=stamp(0), left=3.0, right=3.0),
        CommandSegment(start_ns=stamp(30), left=0.0, right=0.0)]))
    run_to_the_promise(sim)
    rows = [row for batch in bus.published[KEYS.state] for row in zip(batch.tick, batch.command_left, strict=True)]
    # each row carries the rates of the step that ended at it
    assert dict(rows)[30] == 3.0 and dict(rows)[31] == 0.0 and dict(rows)[60] == 0.0
    assert bus.published[KEYS.state][-1].x[-1] > 0.07  # 0.5 s at 0.15 m/s


def test_the_sim_stops_the_wheels_after_the_command_timeout_and_ignores_a_stale_command(bus, sim):
    bus.put(KEYS.cmd_wheels, WheelCommand(left=3.0, right=3.0, stamp_ns=sim.stamp_ns))
    sim.handle_pending()
    for _ in range(30):  # 0.5 s of sim time: still commanded
        sim.advance()
    sim.flush()
    assert bus.last(KEYS.ground_truth).v > 0.1
    bus.put(KEYS.cmd_wheels, WheelCommand(left=-3.0, right=-3.0, stamp_ns=0))  # unstamped: accepted
    bus.put(KEYS.cmd_wheels, WheelCommand(left=3.0, right=3.0, stamp_ns=sim.stamp_ns))
    bus.put(KEYS.cmd_wheels, WheelCommand(left=9.0, right=9.0, stamp_ns=sim.stamp_ns - stamp(1)))  # stale
    sim.handle_pending()
    assert (sim.robots[0].command.left, sim.robots[0].command.right) == (3.0, 3.0)
    for _ in range(60):  # no command for 1 s: stopped after 0.5 s
        sim.advance()
    sim.flush()
    assert (sim.robots[0].command.left, sim.robots[0].command.right) == (0.0, 0.0)
    assert abs(bus.last(KEYS.ground_truth).v) < 0.005
    ticks = [tick for batch in bus.published[KEYS.state] for tick in batch.tick]
    assert ticks == list(range(91))  # one row per tick, in batches of at most 30


def test_non_finite_rates_never_reach_the_physics_and_huge_ones_are_clamped(bus, sim):
    bus.put(KEYS.cmd_wheels, WheelCommand(left=float("nan"), right=1.0, stamp_ns=sim.stamp_ns))
    bus.put(KEYS.cmd_wheels, WheelCommand(left=float("inf"), right=float("-inf"), stamp_ns=sim.stamp_ns))
    bus.set_token(KEYS.lockstep_participant("controller"), True)
    bus.put(KEYS.lockstep_horizon("controller"), Horizon(until_ns=stamp(30), commands=[
        CommandSegment(start_ns=stamp(0), left=float("nan"), right=0.0)]))
    sim.handle_pending()
    refused_promise = f"{KEYS.lockstep_horizon('controller')} (non-finite rates)"
    assert bus.malformed == {"cmd/wheels (non-finite)": 2, refused_promise: 1}
    assert sim.barrier.waiting_for(sim.stamp_ns) == ["controller"]  # the refused promise promised nothing
    bus.put(KEYS.cmd_wheels, WheelCommand(left=1e308, right=-1e308, stamp_ns=sim.stamp_ns))
    sim.handle_pending()
    for _ in range(30):
        sim.advance()
    sim.flush()
    last = bus.published[KEYS.state][-1]
    assert (last.command_left[-1], last.command_right[-1]) == (20.0, -20.0)  # --max-wheel-rate
    assert all(math.isfinite(v) for v in (last.x[-1], last.y[-1], last.theta[-1]))


def test_a_stamp_no_int64_holds_is_refused_where_it_enters(bus, tmp_path):
    node = MarkerService(bus, KEYS, threading.Event(), tmp_path / "markers.jsonl", [])
    bus.put_bytes(KEYS.state, msgspec.msgpack.encode({**msgspec.structs.asdict(state([0])), "stamp_ns": [2**63]}))
    node.handle_pending()
    assert bus.malformed == {KEYS.state: 1} and node.truth.latest_stamp is None


# -- faults: values checked where they enter -----------------------------------------------


def test_a_wheel_command_stamped_far_from_sim_time_is_refused_and_pins_nothing(bus, sim):
    bus.put(KEYS.cmd_wheels, WheelCommand(left=5.0, right=5.0, stamp_ns=2**63 - 1))
    bus.put(KEYS.cmd_wheels, WheelCommand(left=1.0, right=1.0, stamp_ns=sim.stamp_ns))
    sim.handle_pending()
    assert bus.malformed == {"cmd/wheels (stamp outside the window)": 1}
    assert (sim.robots[0].command.left, sim.robots[0].command.right) == (1.0, 1.0)  # the next honest command still wins


def test_a_state_batch_from_far_ahead_or_of_an_unconfirmed_epoch_is_refused_and_a_new_sim_run_drops_the_goals(
        bus):
    node = controller(bus)
    bus.query(KEYS.controller_goals, GoalsRequest(goals=[Goal(x=100.0, y=0.0)]))
    node.handle_pending()
    sim_at(node, bus, 0)
    promised = len(promises(bus))
    bus.put(KEYS.state, state([10**6]))  # a forged tick: would make every real one look old
    node.handle_pending()
    node.after_event()
    assert bus.malformed == {"state (tick jump)": 1} and len(promises(bus)) == promised
    sim_at(node, bus, *range(1, 31))
    assert node.sim_tick == 30
    bus.put(KEYS.state, state([0], epoch=7))  # a claim that the sim restarted: nobody answers for epoch 7
    node.handle_pending()
    node.after_event()
    assert not node.executor.idle and node.sim_tick == 30
    assert bus.malformed["state (unconfirmed epoch)"] == 1
    # The sim restarted: its token and its sim/info say epoch 7; time from zero, a new world.
    restarted(bus, epoch=7)
    node.epochs.last_check = -1e9  # (the check is asked again no sooner than twice a second)
    bus.put(KEYS.state, state([0], epoch=7))
    node.handle_pending()
    node.after_event()
    assert node.executor.idle and node.sim_tick == 0
    assert promises(bus)[-1].until_ns == stamp(1)  # idle, tick by tick, on the new sim's time
    assert bus.last(KEYS.controller_status).aborted.startswith("the simulator restarted (epoch 7, was 0)")


def test_a_closed_loop_goal_that_makes_no_progress_is_aborted_naming_what_it_touches(bus):
    node = controller(bus, CLOSED_LOOP, control_period=6)
    bus.query(KEYS.controller_goals, GoalsRequest(goals=[Goal(x=1.0, y=0.0, label="leg")]))
    node.handle_pending()
    for start in range(0, 7 * 60, 6):  # 7 s of sim time; the odometry never moves (wheels slip on a box)
        bus.put(KEYS.odom_batch, odometry(list(range(start, start + 6))))
        bus.put(KEYS.state, state(list(range(start, start + 6)), contacts=["box_north"]))
        node.handle_pending()
        node.after_event()
    status = bus.last(KEYS.controller_status)
    assert status.aborted.startswith("goal 0 (leg) made no progress for 5 s of sim time")
    assert status.aborted.endswith("touching box_north") and status.current_action == "idle"
    assert promises(bus)[-1].commands[-1].left == 0.0


def test_requests_with_values_outside_the_world_or_oversized_labels_get_error_replies(bus, sim, tmp_path):
    node = MarkerService(bus, KEYS, threading.Event(), tmp_path / "markers.jsonl", [])
    mark = bus.query(KEYS.markers_mark, MarkRequest(stamp_ns=0, label="x" * 201))
    node.handle_pending()
    assert mark.error == "label of 201 characters; at most 200"
    reset = bus.query(KEYS.sim_reset, ResetRequest(x=1e6, y=0.0))
    sim.handle_pending()
    assert reset.error == "reset pose (1e+06, 0) is off the floor (|x|, |y| <= 50 m)"
    goals = controller(bus)
    long_label = bus.query(KEYS.controller_goals, GoalsRequest(goals=[Goal(x=1.0, y=0.0, label="y" * 500)]))
    goals.handle_pending()
    assert long_label.error == "goal 0: label of 500 characters; at most 200; no goal was queued"


# -- what a role may send, checked whole and bounded ----------------------------------------


def test_a_batch_whose_columns_differ_or_that_is_empty_is_counted_and_never_handed_on():
    node = OdometryService(FakeBus(), KEYS, threading.Event(), RobotParams())
    ragged = msgspec.structs.asdict(state([0, 1]))
    ragged["x"] = [0.0]
    node.bus.put_bytes(KEYS.state, msgspec.msgpack.encode(ragged))
    node.bus.put_bytes(KEYS.state, msgspec.msgpack.encode(msgspec.structs.asdict(state([]))))
    unordered = msgspec.structs.asdict(state([0, 1]))
    unordered["stamp_ns"] = unordered["stamp_ns"][::-1]
    node.bus.put_bytes(KEYS.state, msgspec.msgpack.encode(unordered))
    node.handle_pending()
    assert node.bus.malformed == {KEYS.state: 3}
    assert not node.bus.published[KEYS.odom_batch]
    with pytest.raises(ValueError, match="columns differ in length"):
        OdometryBatch(stamp_ns=[1, 2], x=[0.0], y=[0.0] * 2, theta=[0.0] * 2, v=[0.0] * 2, omega=[0.0] * 2,
                      distance=[0.0] * 2)


def test_an_odometry_with_nothing_to_resume_from_publishes_nothing_until_a_reset():
    bus = FakeBus()  # no keeper answers odom/resume, and the run is under way (tick 500)
    bus.responders[KEYS.sim_history] = lambda request: rows_after([state([400, 401])], request.after_stamp_ns,
                                                                  request.max_rows)
    node = OdometryService(bus, KEYS, threading.Event(), RobotParams())
    bus.put(KEYS.state, state([500, 501], wheels=[(1.0, 1.0), (2.0, 2.0)]))
    node.handle_pending()
    assert not bus.published[KEYS.odom_batch] and not bus.published[KEYS.odom]
    pose = bus.query(KEYS.odom_pose)
    node.handle_pending()
    assert pose.error == "no pose: nothing to resume from, waiting for odom/reset"
    reset = bus.query(KEYS.odom_reset, ResetRequest(x=1.0, after_stamp_ns=stamp(501)))
    node.handle_pending()
    assert reset.answer(Odometry).x == 1.0
    assert bus.last(KEYS.odom_batch).resume.x == 1.0  # the reset's state, for the keepers
    bus.put(KEYS.state, state([502, 503], wheels=[(3.0, 3.0), (4.0, 4.0)]))
    node.handle_pending()
    assert bus.last(KEYS.odom_batch).stamp_ns == [stamp(502), stamp(503)]


def test_an_odometry_resumes_from_the_newest_state_a_keeper_has(bus):
    first = OdometryService(bus, KEYS, threading.Event(), RobotParams())
    bus.put(KEYS.state, state([0, 1, 2], wheels=[(0.0, 0.0), (1.0, 1.0), (2.0, 2.0)]))
    first.handle_pending()
    kept = bus.last(KEYS.odom_batch).resume
    again = FakeBus()
    again.responders[KEYS.odom_resume] = lambda _request: kept
    again.responders[KEYS.sim_history] = lambda request: rows_after([state([3], wheels=[(3.0, 3.0)])],
                                                                    request.after_stamp_ns, request.max_rows)
    second = OdometryService(again, KEYS, threading.Event(), RobotParams())
    again.put(KEYS.state, state([4], wheels=[(4.0, 4.0)]))
    second.handle_pending()
    bus.put(KEYS.state, state([3, 4], wheels=[(3.0, 3.0), (4.0, 4.0)]))
    first.handle_pending()
    assert again.last(KEYS.odom_batch).resume == bus.last(KEYS.odom_batch).resume  # the same bits


def test_a_mission_may_hold_time_but_not_command_and_early_promises_are_bounded(bus, sim):
    bus.set_token(KEYS.lockstep_participant("mission"), True)
    bus.put(KEYS.lockstep_horizon("mission"), Horizon(until_ns=stamp(600), paused=True, commands=[
        CommandSegment(start_ns=0, left=5.0, right=5.0)]))
    sim.handle_pending()
    assert bus.malformed == {f"{KEYS.lockstep_horizon('mission')} (commands)": 1}
    assert sim.barrier.waiting_for(sim.stamp_ns) == ["mission"] and not sim.robots[0].schedule
    for index in range(1000):  # promises of names with no token: kept for a few only
        bus.put(KEYS.lockstep_horizon(f"stranger{index}"), Horizon(until_ns=stamp(1)))
    sim.handle_pending()
    assert len(sim.early) == 64 and "stranger999" in sim.early


def test_counters_keep_a_bounded_number_of_keys():
    bus = FakeBus()
    for index in range(1000):
        bus.count_malformed(f"wheelmesh/diffbot/junk/{index}", "junk")
    assert len(bus.malformed) == BoundedCounter.MAX_COUNTED_KEYS + 1
    assert bus.malformed[BoundedCounter.OTHER_KEYS] == 1000 - BoundedCounter.MAX_COUNTED_KEYS


# -- the ROS 2 bridge's mesh half -----------------------------------------------------------


class RecordingSide:
    """Stands for RosSide: what the bridge would publish on ROS, by topic name."""

    def __init__(self):
        self.published: dict[str, list[dict]] = {}

    def publish(self, topic, fields: dict) -> None:
        self.published.setdefault(topic.name, []).append(fields)


def test_the_bridge_holds_wheel_rates_stops_a_twist_after_its_timeout_and_streams_every_row(bus):
    bridge = Ros2Bridge(bus, KEYS, threading.Event())
    side = RecordingSide()
    bridge.attach(side)
    bus.put(KEYS.state, state([0, 1]))
    bridge.inbox.put(WheelRate(0, 3.0))
    bridge.inbox.put(WheelRate(1, 3.0))
    bridge.handle_pending()
    for tick in range(2, 62):  # a second of sim time: the rates are sent again with every batch
        bus.put(KEYS.state, state([tick]))
        bridge.handle_pending()
    sent = bus.published[KEYS.cmd_wheels]
    assert len(sent) == 62 and (sent[-1].left, sent[-1].right, sent[-1].stamp_ns) == (3.0, 3.0, stamp(61))
    assert [f["clock"] for f in side.published["/clock"]][-1] == {"sec": 1, "nanosec": stamp(61) - 10**9}
    bridge.inbox.put(BodyTwist(0.2, 0.0))
    bridge.handle_pending()
    assert (bus.last(KEYS.cmd_wheels).left, bus.last(KEYS.cmd_wheels).right) == pytest.approx((4.0, 4.0))
    for tick in range(62, 62 + 40):  # 0.5 s of sim time after the twist (30 ticks) and beyond
        bus.put(KEYS.state, state([tick]))
        bridge.handle_pending()
    after = [c for c in bus.published[KEYS.cmd_wheels] if c.stamp_ns > stamp(61)]
    # Stopped at the first tick 0.5 s of sim time after the twist (tick 61 + 30), once.
    assert (after[-1].left, after[-1].right, after[-1].stamp_ns) == (0.0, 0.0, stamp(91))
    assert sum(1 for c in after if (c.left, c.right) == (0.0, 0.0)) == 1
    bus.put(KEYS.odom_batch, odometry([100, 101], x=0.5))
    bridge.handle_pending()
    assert [f["pose"]["pose"]["position"]["x"] for f in side.published["/odom"]] == [0.5, 0.5]


def test_the_bridge_in_lockstep_holds_time_for_a_ros_driver_then_each_tick_for_its_answers(bus, monkeypatch):
    """`ros2 --lockstep`: a pause until a ROS node drives; then each tick is promised once
    its window has passed, with the rates that came in it from that tick's stamp (not on
    cmd/wheels); a rate that came between windows is counted late and takes effect from
    the next tick."""
    import time

    from services.nodes.ros2_bridge import service
    from services.nodes.ros2_bridge.answer_window import AnswerWindow

    monkeypatch.setattr(service, "START_AFTER_S", 0.0)
    bridge = Ros2Bridge(bus, KEYS, threading.Event(), window=AnswerWindow(quiet_s=0.01, more_s=0.01, bound_s=1.0))
    side = RecordingSide()
    driving = []
    side.driver_present = lambda: bool(driving)
    bridge.attach(side)
    horizons = KEYS.lockstep_horizon("ros2")

    def tick_passes(tick: int) -> Horizon:
        bus.put(KEYS.lockstep_state, state([tick]))
        bridge.handle_pending()
        while bridge.window.stamp_ns is not None:  # its window passes
            time.sleep(bridge.next_wait_s())
            bridge.after_event()
        return bus.last(horizons)

    bus.put(KEYS.lockstep_state, state([0]))
    bridge.handle_pending()
    bridge.after_event()
    assert bus.last(horizons) == Horizon(until_ns=stamp(0), paused=True)  # no ROS node drives: time stays
    driving.append(True)
    bridge.after_event()  # one drives: the tick's /clock again, for its first
    assert len(side.published["/clock"]) == 2
    for side_index in (0, 1):
        bridge.inbox.put(WheelRate(side_index, 3.0, time.monotonic()))
    bridge.handle_pending()
    time.sleep(0.02)
    bridge.after_event()
    assert bus.last(horizons) == Horizon(until_ns=stamp(1), commands=[CommandSegment(start_ns=stamp(0), left=3.0,
                                                                                     right=3.0)], wake_ns=stamp(1))
    bridge.inbox.put(WheelRate(0, 1.0, time.monotonic()))  # between two windows: late
    bridge.handle_pending()
    assert bus.malformed == {"ros2 (late answers)": 1}
    assert bridge.window.quiet_s > 0.02  # twice how late it came, at least
    assert tick_passes(1).commands == [CommandSegment(start_ns=stamp(1), left=1.0, right=3.0)]
    assert tick_passes(2).until_ns == stamp(3)  # a tick without answers goes on after its window
    assert KEYS.cmd_wheels not in bus.published  # the promises carry the rates


def test_the_bridge_describes_the_robot_once_per_sim_run_as_the_urdf_places_its_links(bus):
    """/robot_description (the URDF, nominal geometry) and /tf_static (base_link to each
    other link at its joint's origin) once the sim tells its geometry, again for a new run."""
    import xml.etree.ElementTree as ET

    bridge = Ros2Bridge(bus, KEYS, threading.Event())
    side = RecordingSide()
    bridge.attach(side)
    for tick in range(3):
        bus.put(KEYS.state, state([tick]))
        bridge.handle_pending()
    assert len(side.published["/robot_description"]) == 1 and len(side.published["/tf_static"]) == 1
    robot = ET.fromstring(side.published["/robot_description"][0]["data"])
    joints = {j.find("child").get("link"): [float(v) for v in j.find("origin").get("xyz").split()]
              for j in robot.iter("joint")}
    statics = side.published["/tf_static"][0]["transforms"]
    assert {t["child_frame_id"] for t in statics} == set(joints) == {"left_wheel", "right_wheel", "caster"}
    for t in statics:
        offset = t["transform"]["translation"]
        assert t["header"]["frame_id"] == "base_link"
        assert [offset["x"], offset["y"], offset["z"]] == joints[t["child_frame_id"]]
    assert joints["left_wheel"][1] == 0.16  # half the nominal separation
    first_run = bus.responders[KEYS.sim_info](None)
    bus.responders[KEYS.sim_info] = lambda _request: msgspec.structs.replace(first_run, epoch=7)
    bus.put(KEYS.state, state([0], epoch=7))  # a new sim run
    bridge.handle_pending()
    assert len(side.published["/robot_description"]) == 2


def test_a_twist_is_scaled_to_the_wheel_limit_keeping_its_curvature():
    left, right = limited_wheel_rates(WheelGeometry(0.05, 0.05, 0.32), 2.0, 1.0, 20.0)
    assert max(abs(left), abs(right)) == pytest.approx(20.0)
    assert (right - left) / (right + left) == pytest.approx((1.0 * 0.32) / (2 * 2.0))  # omega b / 2v, unchanged


def test_taking_from_an_inbox_never_hangs_where_simplequeue_get_can():
    """CPython's SimpleQueue.get(timeout) waits forever when it finds the queue's lock
    free but nothing queued and its deadline has passed by the time it looks again (a
    preemption longer than the timeout: the sim hung so at 0.7 ms on a loaded machine).
    A fresh queue is in that state, and so is one whose last item a get took without the
    lock; `take` is never caught by it."""
    import queue

    from shared.mesh.bus import take

    def many_takes(finished: threading.Event) -> None:
        for round_ in range(2_000):
            inbox = queue.SimpleQueue()  # its lock free, nothing queued
            if round_ % 2:
                inbox.put(1)
                take(inbox, 1e-6)  # the item, taken without the lock: the lock is left free
            with contextlib.suppress(queue.Empty):
                take(inbox, 1e-6)
        finished.set()

    finished = threading.Event()
    threading.Thread(target=many_takes, args=(finished,), daemon=True).start()
    assert finished.wait(60), "a take waited past its timeout"


def test_the_mission_ends_at_the_tick_its_last_goal_ended_whatever_statuses_arrive_with_it():
    """Under load the status of the last goal's end and the idle statuses after it (every
    0.5 s of sim time) can arrive in one drain. The end instant counts from the goal's end,
    not from the newest status: a robot at rest creeps in PyBullet, so a later instant is
    another pose (two lockstep laps were not bit-identical under load)."""
    from services.tools.boxes_mission import SETTLE_S, BoxesMission, MissionPlan, MissionStart
    from shared.contract.messages import ControllerStatus, Goal, GoalsReply, Marker, MarkerList, Pose2D

    fake = FakeBus()
    mission = BoxesMission(fake, KEYS, progress=lambda _line: None)
    marks: list = []

    def mark(request):
        marks.append(request)
        return Marker(index=len(marks), stamp_ns=request.stamp_ns, label=request.label, odom=Pose2D(), truth=Pose2D())

    fake.responders[KEYS.markers_mark] = mark
    fake.responders[KEYS.markers] = lambda _request: MarkerList(markers=[
        Marker(index=0, stamp_ns=2_000_000_000, label="only", odom=Pose2D(), truth=Pose2D())])
    plan = MissionPlan(laps=1, goals=[Goal(x=1.0, y=0.0, label="only")], timeout_s=10.0, ready_timeout_s=10.0,
                       markers_before=0)
    started = MissionStart(start_ns=1_000_000_000, odom_start=(0.0, 0.0, 0.0),
                           reply=GoalsReply(accepted=1, queue_length=1, goals_total=1, instance=7))

    def status(stamp_ns: int, done: int) -> ControllerStatus:
        return ControllerStatus(stamp_ns=stamp_ns, mode="open-loop", queue_length=0,
                                current_action="idle" if done else "FORWARD", goals_done=done, goals_total=1,
                                actions_done=done, left=0.0, right=0.0, instance=7)

    fake.put(KEYS.controller_status, status(started.start_ns, 0))
    mission.watch.take()  # as prepare() does: the controller is there
    ended_ns = 2_000_000_000
    for stamp in (ended_ns, ended_ns + 500_000_000, ended_ns + 1_000_000_000):
        fake.put(KEYS.controller_status, status(stamp, 1))  # in the inbox together before the mission looks
    summary = mission.drive(plan, started)
    assert [m.stamp_ns for m in marks] == [started.start_ns, ended_ns + int(SETTLE_S * 1e9)]
    assert summary.final.stamp_ns == ended_ns + int(SETTLE_S * 1e9)


def test_a_mission_whose_drives_have_no_marker_names_them_and_is_not_whole(monkeypatch, tmp_path):
    """A controller whose marks never reached the marker recorder (a pair left unlinked
    after a cut) lost the drives' markers; the mission still ended 0 with one marker. Its
    summary now names the drives without one, and the mission ends in an error that does."""
    from services.tools import boxes_mission
    from services.tools.boxes_mission import BoxesMission, MissionPlan, MissionStart, incomplete_mission
    from shared.contract.messages import ControllerStatus, Goal, GoalsReply, Marker, MarkerList, Pose2D

    monkeypatch.setattr(boxes_mission, "MARKERS_TIMEOUT_S", 0.2)
    fake = FakeBus()
    mission = BoxesMission(fake, KEYS, progress=lambda _line: None)
    fake.responders[KEYS.markers_mark] = lambda request: Marker(index=0, stamp_ns=request.stamp_ns,
                                                                label=request.label, odom=Pose2D(), truth=Pose2D())
    fake.responders[KEYS.markers] = lambda _request: MarkerList(markers=[
        Marker(index=0, stamp_ns=2_000_000_000, label="lap 1 leg 1", odom=Pose2D(), truth=Pose2D())])
    goals = [Goal(x=1.0, y=0.0, label="lap 1 leg 1"), Goal(x=1.0, y=1.0, label="lap 1 leg 2")]
    plan = MissionPlan(laps=1, goals=goals, timeout_s=10.0, ready_timeout_s=10.0, markers_before=0)
    started = MissionStart(start_ns=1_000_000_000, odom_start=(0.0, 0.0, 0.0),
                           reply=GoalsReply(accepted=2, queue_length=2, goals_total=2, instance=7))
    for stamp_ns in (3_000_000_000, 4_000_000_000):  # the drives done, then time for the settled end
        fake.put(KEYS.controller_status, ControllerStatus(
            stamp_ns=stamp_ns, mode="open-loop", queue_length=0, current_action="idle", goals_done=2,
            goals_total=2, actions_done=4, left=0.0, right=0.0, instance=7))
    summary = mission.drive(plan, started)
    assert summary.markers_missing == ["lap 1 leg 2"]
    error = incomplete_mission(summary, tmp_path / "summary.json")
    assert error is not None and "no marker for 1 drive(s) after 0.2 s: lap 1 leg 2" in error
    whole = msgspec.structs.replace(summary, markers_missing=[])
    assert incomplete_mission(whole, tmp_path / "summary.json") is None
    assert "markers_missing" not in msgspec.json.decode(msgspec.json.encode(whole))  # the usual summary, unchanged
