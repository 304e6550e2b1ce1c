"""The controller, the markers, `wheelmesh up` and the mission through real processes."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import pytest

from shared.contract.messages import (
    Goal,
    GoalsReply,
    GoalsRequest,
    GroundTruth,
    Marker,
    MarkerList,
    MarkRequest,
    ServiceStats,
)
from shared.mesh.bus import RequestError

from conftest import LocalMesh, free_port, run_cli, run_up_and_mission, wait_for

pytestmark = pytest.mark.integration


def test_one_open_loop_lap_through_up_and_mission(tmp_path):
    summary, _stream, tap = run_up_and_mission(tmp_path)
    run_dir = tmp_path / "run"
    for moment in ("initial", "final"):
        stamp = summary[moment]["stamp_ns"]
        # The summary's poses are exactly the messages of that instant.
        assert summary[moment]["true"]["x"] == tap.truth[stamp].x
        assert summary[moment]["odom"]["theta"] == tap.odom[stamp].theta
    assert summary["initial"]["true"] == pytest.approx({"x": 0, "y": 0, "theta": 0}, abs=1e-3)
    assert summary["mode"] == "open-loop"
    assert [lap["lap"] for lap in summary["laps"]] == [1]
    # Open loop on the nominal robot ends within a few cm of the start (seed: 0.53 m after 10).
    assert summary["closure"]["true_distance_from_start_m"] < 0.05
    markers = [json.loads(line) for line in (run_dir / "markers.jsonl").read_text().splitlines()]
    # One per FORWARD, between the two the mission takes for Table 3.
    assert [m["label"] for m in markers] == ["mission start", *(f"lap 1 leg {i}" for i in range(1, 5)),
                                             "mission end"]
    assert summary["markers"] == 4
    for service in ("sim", "odometry", "controller", "markers"):
        assert "session closed" in (run_dir / f"{service}.log").read_text()


def test_closed_loop_demo_closes_the_lap_and_records_it(tmp_path):
    run_dir = tmp_path / "run"
    demo = run_cli("demo", "--laps", "1", "--mode", "closed-loop", "--endpoint", f"tcp/127.0.0.1:{free_port()}",
                   "--run-dir", str(run_dir))
    assert demo.returncode == 0, demo.stderr[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["mode"] == "closed-loop"
    assert summary["closure"]["true_distance_from_start_m"] < 0.01
    assert summary["closure"]["odom_error_m"] < 0.01
    assert summary["markers"] == 4
    verify = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(run_dir / "mission.rrd")],
                            capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr
    assert (run_dir / "mission.png").stat().st_size > 1000


def test_a_bad_goal_gets_an_error_and_nothing_is_queued(mesh: LocalMesh):
    mesh.start_sim()
    mesh.start("controller")
    mesh.wait_until_answering("controller")
    goals = [Goal(x=1.0, y=0.0), Goal(x=float("nan"), y=0.0)]
    with pytest.raises(RequestError, match="goal 1: x must be finite, got nan; no goal was queued"):
        mesh.bus.request(mesh.keys.controller_goals, GoalsRequest(goals=goals), GoalsReply)
    replies = list(mesh.bus.session.get(mesh.keys.controller_goals, payload=b"\x93junk", timeout=5))
    assert replies[0].err is not None
    assert b"malformed GoalsRequest" in replies[0].err.payload.to_bytes()
    with pytest.raises(RequestError, match="empty request: a GoalsRequest is required"):
        mesh.bus.request(mesh.keys.controller_goals, None, GoalsReply)
    reply = mesh.bus.request(mesh.keys.controller_goals, GoalsRequest(goals=[Goal(x=0.5, y=0.0)]), GoalsReply)
    assert (reply.accepted, reply.goals_total) == (1, 1)  # the refused batch left no trace


def test_killing_the_controller_mid_drive_lets_the_command_timeout_stop_the_robot(mesh: LocalMesh):
    """Closed loop, so the controller's promises reach one control period ahead: the sim
    waits for the next one, the dead controller's token goes, and the command in force
    runs into the timeout. (An open-loop promise covers a whole drive; the sim keeps it.)"""
    mesh.start_sim("--command-timeout", "0.5")
    mesh.let_time_run()  # time goes on without the controller
    mesh.start("odometry")
    controller = mesh.start("controller", "--mode", "closed-loop")
    mesh.wait_until_answering("controller", "odometry")
    truths: list[GroundTruth] = []
    mesh.bus.subscribe(mesh.keys.ground_truth, GroundTruth, truths.append)
    mesh.bus.request(mesh.keys.controller_goals, GoalsRequest(goals=[Goal(x=3.0, y=0.0)]), GoalsReply)
    wait_for(lambda: truths and truths[-1].v > 0.1, timeout=30, what="the robot to drive")
    controller.stop(signal.SIGKILL)
    killed_at = truths[-1].stamp_ns
    wait_for(lambda: truths[-1].stamp_ns > killed_at + 2_000_000_000, timeout=30, what="2 s of sim time")
    after = [t for t in truths if t.stamp_ns > killed_at + 1_000_000_000]
    assert max(abs(t.v) for t in after) < 0.005  # stopped within 0.5 s (+ the lease of the dead link)
    assert "stopping the wheels" in mesh.services["sim"].output


def test_markers_survive_a_restart_of_the_markers_service(mesh: LocalMesh, tmp_path):
    markers_file = tmp_path / "markers.jsonl"
    mesh.start_sim()
    mesh.let_time_run()
    mesh.start("odometry")
    markers = mesh.start("markers", "--file", str(markers_file))
    mesh.wait_until_answering("markers", "odometry")
    wait_for(lambda: len(mesh.bus.request(mesh.keys.stats("markers"), None, ServiceStats).received) == 2,
             timeout=30, what="poses reaching the markers service")
    first = [mesh.bus.request(mesh.keys.markers_mark, MarkRequest(label=f"m{i}"), Marker) for i in range(3)]
    assert [m.index for m in first] == [0, 1, 2]
    assert all(m.odom is not None and m.truth is not None for m in first)
    assert markers.stop(signal.SIGTERM) == 0
    mesh.start("markers:again", "--file", str(markers_file))
    mesh.wait_until_answering("markers")
    reloaded = mesh.bus.request(mesh.keys.markers, None, MarkerList).markers
    assert reloaded == first
    assert mesh.bus.request(mesh.keys.markers_mark, MarkRequest(label="after"), Marker).index == 3
    assert len(markers_file.read_text().splitlines()) == 4
