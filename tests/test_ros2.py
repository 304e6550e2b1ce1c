"""ROS 2 nodes drive and read the robot: real rclpy nodes (tests/ros2_nodes/, no wheelmesh
import) in processes of their own, against `wheelmesh ros2` and a real mesh. Each test has
a random ROS_DOMAIN_ID, discovery on loopback only and its ROS logs in its own folder."""

from __future__ import annotations

import json
import math
import os
import random
import re
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import yaml
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from shared.contract.mcap_format import read_log
from shared.contract.messages import GroundTruth, Marker, MarkerList, OdometryBatch, odometry_rows
from shared.mesh.batch_history import fetch_history

from conftest import REPO, LocalMesh, free_port, run_cli, wait_for

# One worker for all: each ROS test paces a sim at real time (and picks a domain id at random).
pytestmark = [pytest.mark.integration, pytest.mark.xdist_group("ros2")]
NODES = Path(__file__).parent / "ros2_nodes"


@pytest.fixture(scope="session")
def ros2_extra() -> None:
    """The ros2 extra in this environment, and tf2_msgs built into it: done here when
    missing (`uv sync --inexact --extra ros2 --extra ros2-build`, `wheelmesh ros2
    --build-tf2-msgs`); the tests skip with one line only where that cannot be done."""
    def importable(module: str) -> bool:
        return subprocess.run([sys.executable, "-c", f"import {module}"], capture_output=True).returncode == 0

    if not importable("rclpy") or not importable("tf2_msgs.msg"):
        installed = subprocess.run(["uv", "sync", "--inexact", "--extra", "ros2", "--extra", "ros2-build"], cwd=REPO,
                                   capture_output=True, text=True, timeout=600)
        if installed.returncode != 0:
            pytest.skip(f"the ros2 extra cannot be installed here: {installed.stderr.strip().splitlines()[-1:]}")
    if not importable("tf2_msgs.msg"):
        built = run_cli("ros2", "--build-tf2-msgs", timeout=600)
        if built.returncode != 0:
            pytest.skip(f"tf2_msgs cannot be built here: {built.stderr.strip()}")


@pytest.fixture
def ros_env(ros2_extra, tmp_path: Path, monkeypatch) -> dict[str, str]:
    """ROS 2's environment for this test, set for every process it starts."""
    env = {"ROS_DOMAIN_ID": str(random.randint(1, 100)), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
           "ROS_LOG_DIR": str(tmp_path / "ros_log")}
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    return env


def ros_node(script: str, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(NODES / script), *args], capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL)


def paced_mesh(mesh: LocalMesh, *, factor: str = "5") -> None:
    """A sim paced at real time times `factor` (as Gazebo runs), the odometry, the markers and the bridge."""
    mesh.start("sim", "--realtime-factor", factor, hub=True)
    mesh.start("odometry")
    mesh.start("markers", "--file", str(mesh.tmp_path / "markers.jsonl"))
    mesh.start("ros2")
    mesh.wait_until_answering("sim", "odometry", "markers", "ros2")


def lines(path: Path, topic: str) -> list[dict]:
    return [row for row in map(json.loads, path.read_text().splitlines()) if row["topic"] == topic]


def test_a_ros2_subscriber_gets_clock_joints_and_the_mesh_odometry_to_the_bit(mesh: LocalMesh, ros_env):
    paced_mesh(mesh)
    received = mesh.tmp_path / "probe.jsonl"
    probe = ros_node("probe.py", str(received), "--seconds", "6", "--wheels", "2.0,3.0")
    assert probe.returncode == 0, probe.stderr[-2000:]
    clocks, joints, odoms, tfs = (lines(received, topic) for topic in ("/clock", "/joint_states", "/odom", "/tf"))
    assert len(clocks) > 600 and len(joints) > 600 and len(odoms) > 600  # 60 Hz x5 for seconds
    stamps = [row["stamp"] for row in clocks]
    assert stamps == sorted(stamps) and all(b - a == 16_666_666 or b - a == 16_666_667
                                            for a, b in zip(stamps, stamps[1:], strict=False))
    assert joints[-1]["name"] == ["left_wheel_joint", "right_wheel_joint"]
    mesh_rows = {row.stamp_ns: row for batch in fetch_history(mesh.bus, mesh.keys.odom_history, OdometryBatch,
                                                               odoms[0]["stamp"] - 1, odoms[-1]["stamp"] + 1)
                 for row in odometry_rows(batch)}
    for ros in odoms:
        row = mesh_rows[ros["stamp"]]
        assert (ros["x"], ros["y"], ros["qz"], ros["qw"], ros["v"], ros["omega"]) == (
            row.x, row.y, row.quaternion[2], row.quaternion[3], row.v, row.omega)
        assert (ros["frame"], ros["child"]) == ("odom", "base_link")
    assert odoms[-1]["x"] != odoms[0]["x"]  # the held wheel rates drove it (past the sim's command timeout)
    transforms = {row["stamp"]: row for row in tfs}
    assert len(transforms) > 600
    for ros in odoms:
        if ros["stamp"] in transforms:
            tf = transforms[ros["stamp"]]
            assert (tf["parent"], tf["child"]) == ("odom", "base_link")
            assert (tf["x"], tf["y"], tf["qz"], tf["qw"]) == (ros["x"], ros["y"], ros["qz"], ros["qw"])
    truth = lines(received, "/ground_truth")
    assert truth and truth[-1]["frame"] == "world"
    # The robot itself, latched (the probe subscribed after the bridge published): the URDF
    # and base_link to each of its other links where the URDF's joints place them.
    [description] = lines(received, "/robot_description")
    joints = {joint.find("child").get("link"): [float(v) for v in joint.find("origin").get("xyz").split()]
              for joint in ET.fromstring(description["urdf"]).iter("joint")}
    statics = {row["child"]: row for row in lines(received, "/tf_static")}
    assert set(statics) == set(joints) == {"left_wheel", "right_wheel", "caster"}
    assert all(row["parent"] == "base_link" and row["xyz"] == joints[link] for link, row in statics.items())


def test_a_seed_style_ros2_controller_drives_a_lap_with_a_marker_after_each_drive(mesh: LocalMesh, ros_env):
    # Timed actions on sim time, as the seed's: a loaded machine's pauses show as overshoot
    # at a high factor (0.67 m at x5 with another test suite beside it); x3 leaves room.
    paced_mesh(mesh, factor="3")
    start = mesh.bus.request(mesh.keys.markers, None, MarkerList).markers
    lap = ros_node("seed_controller.py", timeout=400)
    assert lap.returncode == 0, (lap.stdout + lap.stderr)[-3000:]
    assert "marks 4" in lap.stdout
    markers = wait_for(lambda: (m := mesh.bus.request(mesh.keys.markers, None, MarkerList).markers[len(start):])
                       and len(m) >= 4 and m, timeout=30, what="four markers")
    assert [m.label for m in markers] == ["ros2 mark_position"] * 4
    truths = []
    mesh.bus.subscribe(mesh.keys.ground_truth, GroundTruth, truths.append)
    end = wait_for(lambda: truths and truths[-1], timeout=10, what="the truth")
    distance = math.hypot(end.x, end.y)
    print(f"a seed-style ROS 2 controller's lap: the robot ended {distance:.3f} m from its start "
          f"(the seed's Gazebo lap: 0.53 m); markers at {[round(m.truth.x, 2) for m in markers]}")
    assert distance < 0.6


def lockstep_mesh(mesh: LocalMesh, *, factor: str = "0") -> None:
    """A lockstep sim at `factor` (0: as fast as it can), the odometry, the markers and the
    bridge in the lockstep (`ros2 --lockstep`): time waits for the ROS node that drives."""
    mesh.start("sim", "--lockstep", "--realtime-factor", factor, hub=True)
    mesh.start("odometry")
    mesh.start("markers", "--file", str(mesh.tmp_path / "markers.jsonl"))
    mesh.start("ros2", "--lockstep")
    mesh.wait_until_answering("sim", "odometry", "markers", "ros2")


def lockstep_seed_legs(tmp_path: Path, *, factor: str, legs: int, burn: bool) -> tuple[list[Marker], str, float]:
    """The seed-style controller's first `legs` legs against a lockstep sim at `factor`
    (0: as fast as it can) and `wheelmesh ros2 --lockstep`, beside a CPU burner on every
    core if `burn`: its markers, the bridge's log and the node's wall time."""
    mesh = LocalMesh(tmp_path)
    burners: list[subprocess.Popen] = []
    try:
        lockstep_mesh(mesh, factor=factor)
        if burn:
            burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(os.cpu_count() or 2)]
        started = time.monotonic()
        run = ros_node("seed_controller.py", str(legs), timeout=400)
        wall = time.monotonic() - started
        assert run.returncode == 0, (run.stdout + run.stderr)[-3000:]
        markers = wait_for(lambda: (m := mesh.bus.request(mesh.keys.markers, None, MarkerList).markers)
                           and len(m) >= legs and m, timeout=30, what="a marker after each drive")
    finally:
        for burner in burners:
            burner.kill()
            burner.wait()
        mesh.close()
    return markers, (tmp_path / "ros2.log").read_text(), wall


def late_answers(log: str) -> int:
    """The answers the bridge counted late (its last lockstep line, at its stop)."""
    found = re.findall(r"(\d+) late", log)
    assert found, log[-2000:]
    return int(found[-1])


def test_a_seed_style_ros2_controller_in_lockstep_gives_the_same_marks_at_x5_and_unpaced_beside_a_cpu_burner(
        tmp_path: Path, ros_env):
    """Time waits for the ROS node and each tick for its answers (`ros2 --lockstep`): the
    timer-driven node's marks do not depend on the pace or the load (within 1 cm; to the
    bit on a quiet machine, docs/ros2.md). Beside the burner an answer can come late: the
    bridge counts those that come between windows, but one that lands in the next tick's
    window looks like that tick's (a CI run: 0 counted, one mark 2.5 mm apart)."""
    paced, paced_log, paced_wall = lockstep_seed_legs(tmp_path / "x5", factor="5", legs=1, burn=False)
    loaded, loaded_log, loaded_wall = lockstep_seed_legs(tmp_path / "burn", factor="0", legs=1, burn=True)
    late = late_answers(paced_log), late_answers(loaded_log)
    apart = [math.hypot(a.truth.x - b.truth.x, a.truth.y - b.truth.y) for a, b in zip(paced, loaded, strict=True)]
    print(f"the seed-style node's first leg in lockstep: x5 {paced_wall:.1f} s, unpaced beside a CPU burner "
          f"{loaded_wall:.1f} s of wall time; its marks {max(apart) * 1e3:.2f} mm apart at most; late answers {late}")
    identical = [(m.stamp_ns, m.truth, m.odom) for m in paced] == [(m.stamp_ns, m.truth, m.odom) for m in loaded]
    print(f"the marks {'equal' if identical else 'not equal'} to the bit")
    assert len(paced) == len(loaded) == 1
    assert max(apart) < 0.01, apart


def test_cmd_vel_drives_1_m_and_the_robot_stops_after_the_timeout(mesh: LocalMesh, ros_env):
    # Real time x1: the node sends at 10 Hz of sim time, and the timeout is 0.5 s of it, so
    # a loaded machine's pauses must not stop the robot early (at x2, a CI run's stopped it
    # at 0.94 m). Not in lockstep: the probe writes every message it gets, and a node that
    # slow to answer holds every tick (its answers came late, the windows grew).
    paced_mesh(mesh, factor="1")
    received = mesh.tmp_path / "probe.jsonl"
    probe = ros_node("probe.py", str(received), "--seconds", "10", "--cmd-vel", "0.2,5.0")  # 1 m at 0.2 m/s
    assert probe.returncode == 0, probe.stderr[-2000:]
    truth = lines(received, "/ground_truth")
    moving = [row for row in truth if abs(row["v"]) > 0.01]
    assert moving, "the robot never moved"
    travelled = math.hypot(truth[-1]["x"], truth[-1]["y"])
    stopped_after_ns = truth[-1]["stamp"] - moving[-1]["stamp"]
    print(f"/cmd_vel 0.2 m/s for 5 s of sim time: {travelled:.3f} m; stopped {stopped_after_ns * 1e-9:.1f} s "
          f"of sim time before the probe's end")
    assert 0.95 < travelled < 1.15  # 1 m, and at most the 0.5 s timeout's 0.1 m beyond
    assert abs(truth[-1]["v"]) < 0.005 and stopped_after_ns > 1e9


def test_the_bridge_shows_every_marker_on_markers(mesh: LocalMesh, ros_env):
    paced_mesh(mesh)
    mesh.bus.request(mesh.keys.markers_mark, None, Marker, timeout=15)
    received = mesh.tmp_path / "probe.jsonl"
    probe = ros_node("probe.py", str(received), "--seconds", "3")
    assert probe.returncode == 0, probe.stderr[-2000:]
    arrays = lines(received, "/markers")
    assert arrays and arrays[-1]["count"] == 2  # transient local: a late subscriber gets them; truth and odometry


def test_a_rosbag2_bag_of_a_lap_reads_back_with_rosbags_and_rclpy_to_the_recorded_poses(tmp_path, ros_env):
    run_dir = tmp_path / "run"
    demo = run_cli("demo", "--laps", "1", "--rosbag2", "--endpoint", f"tcp/127.0.0.1:{free_port()}", "--run-dir",
                   str(run_dir))
    assert demo.returncode == 0, demo.stderr[-3000:]
    bag = run_dir / "mission_rosbag2"
    metadata = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert metadata["storage_identifier"] == "mcap" and metadata["version"] == 9
    topics = {t["topic_metadata"]["name"]: t for t in metadata["topics_with_message_count"]}
    assert {"/clock", "/joint_states", "/odom", "/tf", "/ground_truth", "/markers"} <= topics.keys()
    assert all(t["topic_metadata"]["type_description_hash"].startswith("RIHS01_") for t in topics.values())
    # The mesh's own odometry of the lap, as `record` wrote it beside the bag.
    summary = json.loads((run_dir / "summary.json").read_text())
    lap = range(summary["initial"]["stamp_ns"], summary["final"]["stamp_ns"] + 1)  # both recorders were there
    recorded = {row.stamp_ns: row for _topic, _time, batch in read_log(run_dir / "mission.mcap",
                                                                       {"odom/batch": OdometryBatch})
                for row in odometry_rows(batch) if row.stamp_ns in lap}
    typestore = get_typestore(Stores.ROS2_JAZZY)

    def in_lap(message) -> bool:
        stamp = message.header.stamp if hasattr(message, "header") else message.transforms[0].header.stamp
        return stamp.sec * 1_000_000_000 + stamp.nanosec in lap

    with Reader(bag) as reader:
        odom = [m for connection, _t, raw in reader.messages(connections=[c for c in reader.connections
                                                                          if c.topic == "/odom"])
                if in_lap(m := typestore.deserialize_cdr(raw, connection.msgtype))]
        tf = [m for connection, _t, raw in reader.messages(connections=[c for c in reader.connections
                                                                        if c.topic == "/tf"])
              if in_lap(m := typestore.deserialize_cdr(raw, connection.msgtype))]
    assert len(odom) == len(recorded) == len(tf) > 7000
    for message in odom:
        row = recorded[message.header.stamp.sec * 1_000_000_000 + message.header.stamp.nanosec]
        position, orientation = message.pose.pose.position, message.pose.pose.orientation
        assert (position.x, position.y, orientation.z, orientation.w) == (row.x, row.y, *row.quaternion[2:])
    assert tf[-1].transforms[0].child_frame_id == "base_link"
    by_rclpy = subprocess.run([sys.executable, str(NODES / "read_bag.py"), str(bag)], capture_output=True, text=True,
                              timeout=120)
    assert by_rclpy.returncode == 0, by_rclpy.stderr[-2000:]
    for line in by_rclpy.stdout.splitlines():
        ros = json.loads(line)
        if ros["stamp"] not in lap:
            continue
        row = recorded[ros["stamp"]]
        assert (ros["x"], ros["y"], ros["qz"], ros["qw"]) == (row.x, row.y, *row.quaternion[2:])


def test_without_the_extra_the_bridge_says_how_to_install_it_in_one_line(tmp_path):
    hidden = tmp_path / "no_ros" / "rclpy"
    hidden.mkdir(parents=True)
    (hidden / "__init__.py").write_text("raise ImportError('No module named rclpy')\n")
    env = {**os.environ, "PYTHONPATH": str(hidden.parent)}
    result = subprocess.run([sys.executable, "-m", "services.cli", "ros2"], cwd=REPO, capture_output=True, text=True,
                            timeout=60, env=env)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        "wheelmesh ros2: error: the ROS 2 bridge needs the ros2 extra: uv sync --extra ros2 (No module named rclpy)"]
