"""Several robots in one world: where they start, the sim's per-robot keys, commands and
contacts and its one barrier (on the fake bus), and two robots driving a lap together
as real processes: each within its own tolerance, no message of one robot reaching the
other's services, and two runs bit-identical."""

from __future__ import annotations

import argparse
import math
import os
import signal
import threading

import pytest

from services.nodes.sim.command import add_arguments, true_robots
from services.nodes.sim.physics import Physics
from services.nodes.sim.robot import TrueRobot
from services.nodes.sim.service import Pacing, Simulator
from services.tools.fleet_mission import FleetMission
from services.tools.supervision import MeshOptions, ServiceMesh
from shared.contract.course import LAP_LENGTH, MAX_ROBOTS, lap_goals, start_poses
from shared.contract.keys import Keys, robot_names
from shared.contract.messages import (
    WORLD_LIMIT_M,
    ControllerStatus,
    GroundTruth,
    Horizon,
    ServiceStats,
    SimInfo,
    WheelCommand,
)
from shared.core.inverse_kinematics import compose
from shared.mesh.node import ConfigError
from shared.mesh.session import free_port

from conftest import wait_for
from fakes import FakeBus

A, B = Keys("a"), Keys("b")


# -- where a fleet starts ---------------------------------------------------------------


@pytest.mark.parametrize("world, count", [("boxes", 1), ("boxes", 2), ("boxes", 3), ("boxes", 4), ("open", 8),
                                          ("open", MAX_ROBOTS["open"])])
def test_each_robot_starts_apart_and_its_laps_close_where_it_started(world, count):
    starts = start_poses(world, count)
    assert starts[0][:3] == (0.0, 0.0, 0.0)  # the first where the seed's robot starts
    lanes = []  # on the open floor: each robot's lap, as the box its corners span
    for i, first in enumerate(starts):
        for second in starts[i + 1:]:
            assert math.dist(first[:2], second[:2]) >= 2.9  # at least the course's shorter side apart
        pose = first[:3]
        goals = lap_goals(1, first.first_leg)
        corners = []
        for goal in goals:
            pose = compose(pose, goal)
            corners.append(pose[:2])
        assert all(abs(x) <= WORLD_LIMIT_M and abs(y) <= WORLD_LIMIT_M for x, y in corners)  # on the floor
        lanes.append((min(x for x, _ in corners), max(x for x, _ in corners),
                      min(y for _, y in corners), max(y for _, y in corners)))
        assert pose[:2] == pytest.approx(first[:2], abs=1e-9)
        assert math.remainder(pose[2] - first.theta, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
        assert sum(goal.y for goal in goals) == pytest.approx(LAP_LENGTH)
    if world == "open":  # no two laps within a metre of each other
        for i, (x0, x1, y0, y1) in enumerate(lanes):
            for u0, u1, v0, v1 in lanes[i + 1:]:
                assert x1 + 1.0 <= u0 or u1 + 1.0 <= x0 or y1 + 1.0 <= v0 or v1 + 1.0 <= y0


def test_the_boxes_course_has_room_for_four_robots():
    with pytest.raises(ValueError, match="room for 1 to 4 robots.*--world open"):
        start_poses("boxes", MAX_ROBOTS["boxes"] + 1)


def test_robot_names_from_a_count_or_a_list():
    assert robot_names(None) == ["diffbot"]
    assert robot_names("1") == ["diffbot"]
    assert robot_names("3", "bot") == ["bot1", "bot2", "bot3"]
    assert robot_names("a, b") == ["a", "b"]
    for bad, reason in (("a,a", "named twice"), ("0", "between 1 and"), ("a/b", "one key chunk")):
        with pytest.raises(ValueError, match=reason):
            robot_names(bad)


def test_true_geometry_for_every_robot_or_one():
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--true-separation", "0.33", "--true-separation", "b:0.34", "--true-radius-left=a:0.051"])
    a, b = true_robots(args, ["a", "b"])
    assert (a.separation, a.radius_left, b.separation, b.radius_left) == (0.33, 0.051, 0.34, TrueRobot().radius_left)
    for flags, reason in ((["--true-separation", "c:0.3"], "no robot 'c'"),
                          (["--true-separation", "b:x"], "not a number"),
                          (["--true-radius-left", "inf"], "must be finite"),
                          (["--true-separation", "b:-1"], "true robot b: separation must be positive")):
        with pytest.raises(ConfigError, match=reason):
            true_robots(parser.parse_args(flags), ["a", "b"])


# -- one world, two robots (fake bus) ---------------------------------------------------


@pytest.fixture
def world():
    bus = FakeBus()
    starts = [(pose.x, pose.y, pose.theta) for pose in start_poses("boxes", 2)]
    sim = Simulator(bus, [A, B], threading.Event(), Pacing(lockstep=True, batch_ticks=1),
                    lambda: Physics([TrueRobot(), TrueRobot(separation=0.33)], physics_hz=240.0, names=["a", "b"],
                                    starts=starts))
    yield bus, sim
    sim.physics.close()


def test_the_barrier_holds_every_robots_participants(world):
    bus, sim = world
    bus.set_token(A.lockstep_participant("controller"), True)
    bus.set_token(B.lockstep_participant("controller"), True)
    sim.handle_pending()
    assert sim.barrier.waiting_for(sim.stamp_ns) == ["a/controller", "b/controller"]
    bus.put(A.lockstep_horizon("controller"), Horizon(until_ns=sim.timebase.tick_stamp_ns(10)))
    sim.handle_pending()
    assert sim.barrier.waiting_for(sim.stamp_ns) == ["b/controller"]  # a's promise does not move b's robot's time
    bus.put(B.lockstep_horizon("controller"), Horizon(until_ns=sim.timebase.tick_stamp_ns(5)))
    sim.handle_pending()
    assert sim.barrier.reach() == sim.timebase.tick_stamp_ns(5)


def test_a_robots_command_drives_only_that_robot_and_info_lists_both(world):
    bus, sim = world
    b_start = sim.physics.robots[1].pose()[:3]
    bus.put(A.cmd_wheels, WheelCommand(left=3.0, right=3.0))
    sim.handle_pending()
    for _ in range(60):
        sim.advance()
        bus.put(A.cmd_wheels, WheelCommand(left=3.0, right=3.0))
        sim.handle_pending()
    a, b = bus.last(A.ground_truth), bus.last(B.ground_truth)
    assert isinstance(a, GroundTruth) and a.x > 0.1
    assert (b.x, b.y) == pytest.approx(b_start[:2], abs=1e-4)
    assert math.remainder(b.theta - b_start[2], math.tau) == pytest.approx(0.0, abs=1e-4)  # pi is -pi
    info = bus.query(B.sim_info)
    sim.handle_pending()
    reply = info.answer(SimInfo)
    assert (reply.robot, reply.robots) == ("b", ["a", "b"])


def test_robots_collide_and_each_names_the_other(world):
    bus, sim = world
    sim.physics.place(1, 0.45, 0.0, math.pi)  # b 45 cm ahead of a, facing it
    for _ in range(240):
        bus.put(A.cmd_wheels, WheelCommand(left=3.0, right=3.0))
        sim.handle_pending()
        sim.advance()
        if "b" in bus.last(A.ground_truth).contacts:
            break
    assert "b" in bus.last(A.ground_truth).contacts and "a" in bus.last(B.ground_truth).contacts


# -- two robots, real processes ---------------------------------------------------------


def _fleet_lap(tmp_path, *, asymmetric: bool = False) -> tuple[dict, dict[str, ServiceStats]]:
    """One lap of robots a and b in one world, lockstep; their figures and every per-robot
    service's stats at the end."""
    options = MeshOptions(robot="a", robots=["a", "b"], endpoint=f"tcp/127.0.0.1:{free_port()}", run_dir=tmp_path,
                          record=False, restarts=0,
                          sim_args=["--true-separation=b:0.33"] if asymmetric else [])
    mesh = ServiceMesh(options)
    mesh.start()
    try:
        mesh.wait_ready()
        fleet = FleetMission(mesh.bus, mesh.fleet, progress=lambda _line: None).run(1)
        stats = {name: mesh.bus.request(keys.stats(role), None, ServiceStats)
                 for name, (keys, role) in mesh.roles.items() if role != "sim"}
    finally:
        statuses = mesh.stop()
    assert set(statuses.values()) == {0}, statuses
    return fleet, stats


@pytest.mark.integration
def test_two_robots_drive_a_lap_each_on_its_own_keys_and_twice_the_same(tmp_path):
    first, stats = _fleet_lap(tmp_path / "first", asymmetric=True)
    a, b = first.robots["a"], first.robots["b"]
    assert (a.start_leg, b.start_leg) == (0, 2)  # opposite corners
    assert a.closure.odom_error_m < 0.001  # the nominal robot: as alone
    # b's true track is 1 cm wider than the odometry believes: its heading drifts (as alone).
    assert 0.05 < b.closure.odom_error_m < 1.0
    assert abs(b.final.true.x - b.initial.true.x) < 0.5  # yet it drove its own lap
    for name, service in stats.items():
        robot = name.rsplit(".", 1)[-1]
        foreign = {key: n for key, n in service.received.items() if not key.startswith(f"wheelmesh/{robot}/")}
        assert service.received and not foreign, f"{name} received {foreign}"
    second, _ = _fleet_lap(tmp_path / "second", asymmetric=True)
    for robot in ("a", "b"):
        one, two = first.robots[robot], second.robots[robot]
        assert (one.initial.true, one.final.true, one.final.odom) == (two.initial.true, two.final.true, two.final.odom)


@pytest.mark.integration
def test_one_robots_controller_killed_mid_lap_is_replaced_and_both_laps_complete(tmp_path):
    """A fleet's services are each robot's own: b's controller killed mid-lap (closed loop)
    is restarted, the mission sends b what is left, and a's lap is not disturbed."""
    options = MeshOptions(robot="a", robots=["a", "b"], endpoint=f"tcp/127.0.0.1:{free_port()}", run_dir=tmp_path,
                          record=False, restarts=3, control_mode="closed-loop")
    mesh = ServiceMesh(options)
    mesh.start()
    result: dict = {}
    try:
        mesh.wait_ready()
        mesh.watch()
        statuses: list = []
        mesh.bus.subscribe(B.controller_status, ControllerStatus, statuses.append)
        mission = threading.Thread(target=lambda: result.update(
            fleet=FleetMission(mesh.bus, mesh.fleet, progress=lambda _line: None).run(1)))
        mission.start()
        wait_for(lambda: any(s.goals_done >= 2 for s in statuses), timeout=120, what="b's second goal done")
        first = mesh.services["controller.b"].proc.pid
        os.kill(first, signal.SIGKILL)
        mission.join(timeout=300)
        assert mesh.died is None, mesh.died
        assert mesh.restarted == {"controller.b": 1} and mesh.services["controller.b"].proc.pid != first
    finally:
        mesh.stop()
    fleet = result["fleet"]
    for robot in ("a", "b"):
        summary = fleet.robots[robot]
        assert summary.markers == 4, robot  # every drive of both laps marked
        assert summary.closure.true_distance_from_start_m < 0.01, robot  # closed loop: back at its start
