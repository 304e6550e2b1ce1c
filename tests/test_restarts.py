"""Services killed with SIGKILL mid-mission and started again by `wheelmesh up`: what each
restart keeps, measured against an uninterrupted run of the same lap (docs/faults.md, "Faults and
what survives them")."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time

import pytest
from recordings import stamps_of, verify

from shared.contract.messages import ControllerStatus, ServiceStats

from conftest import REPO, FaultedRun, LocalMesh, run_cli, service_pid, wait_for

pytestmark = pytest.mark.integration

DRIVES = [f"lap 1 leg {leg}" for leg in range(1, 5)]
STOP_S = 30.0  # wall s a consumer is stopped (SIGSTOP)
CAUGHT_UP = "state and"  # the recorder's log line after fetching what it missed


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> dict[str, dict]:
    """summary.json of one lap without faults, per controller mode."""
    runs = {}
    for mode in ("open-loop", "closed-loop"):
        run = FaultedRun(tmp_path_factory.mktemp(mode), "--mode", mode)
        status, err, summary, _markers = run.finish()
        assert status == 0, err[-2000:]
        runs[mode] = summary
    return runs


def assert_every_tick(stamps: set[int]) -> None:
    ticks = {round(stamp * 60e-9) for stamp in stamps}
    missing = sorted(set(range(max(ticks) + 1)) - ticks)
    assert not missing, f"{len(missing)} ticks in no segment, from {missing[0]} to {missing[-1]}"


def drive_labels(markers: list[dict]) -> list[str]:
    return sorted(m["label"] for m in markers if m["label"] in DRIVES)


def test_a_killed_odometry_resumes_to_the_last_bit(tmp_path, uninterrupted):
    run = FaultedRun(tmp_path)
    killed_at = run.kill_at(40.0, "odometry")
    status, err, summary, markers = run.finish()
    assert status == 0, err[-2000:]
    # Checkpoint + the rows it missed from sim/history: the same odometry as without the fault.
    reference = uninterrupted["open-loop"]
    for frame in ("true", "odom"):
        assert summary["final"][frame] == reference["final"][frame]
    assert summary["closure"] == reference["closure"]
    assert drive_labels(markers) == DRIVES
    log = (run.run_dir / "odometry.log").read_text()
    assert "resumed from" in log and "caught up on" in log
    print(f"odometry killed at sim time {killed_at:.1f} s: final odometry identical to the uninterrupted run")


def test_an_odometry_started_again_by_hand_resumes_from_the_mesh_to_the_last_bit(mesh: LocalMesh, uninterrupted):
    """No `up`, no --checkpoint, no volume: the controller and the markers keep the newest
    odometry state (`odom/resume`); the odometry started again the same way takes it up
    and goes on from the rows after it (from the sim's next batch, or sim/history), bit
    for bit."""
    mesh.start_sim()
    mesh.start("odometry")
    mesh.start("controller", "--mode", "closed-loop")
    mesh.start("markers", "--file", str(mesh.tmp_path / "markers.jsonl"))
    mesh.wait_until_answering("sim", "odometry", "controller", "markers")
    run_dir = mesh.tmp_path / "run"
    mission = subprocess.Popen([sys.executable, "-m", "services.cli", "mission", "boxes", "--laps", "1", "--connect",
                                mesh.endpoint, "--run-dir", str(run_dir)], cwd=REPO, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    try:
        statuses = []
        mesh.bus.subscribe(mesh.keys.controller_status, ControllerStatus, statuses.append)
        wait_for(lambda: statuses and statuses[-1].goals_total and statuses[-1].stamp_ns > 40e9, timeout=120,
                 what="sim time 40 s")
        mesh.services["odometry"].proc.kill()
        mesh.services["odometry"].proc.wait()
        again = mesh.start("odometry:again")
        _out, err = mission.communicate(timeout=300)
    finally:
        mission.kill()
    assert mission.returncode == 0, err[-2000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    reference = uninterrupted["closed-loop"]
    for frame in ("true", "odom"):
        assert summary["final"][frame] == reference["final"][frame]
    assert "resumed from the state the mesh keeps (odom/resume)" in again.output


def test_a_closed_loop_without_its_odometry_holds_the_world_and_the_mission_names_it(mesh: LocalMesh):
    mesh.start_sim()
    odometry = mesh.start("odometry")
    mesh.start("controller", "--mode", "closed-loop")
    mesh.start("markers", "--file", str(mesh.tmp_path / "markers.jsonl"))
    mesh.wait_until_answering("sim", "odometry", "controller", "markers")
    mission = subprocess.Popen([sys.executable, "-m", "services.cli", "mission", "boxes", "--laps", "1", "--connect",
                                mesh.endpoint, "--run-dir", str(mesh.tmp_path / "run")], cwd=REPO,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        statuses = []
        mesh.bus.subscribe(mesh.keys.controller_status, ControllerStatus, statuses.append)
        wait_for(lambda: statuses and statuses[-1].goals_total and statuses[-1].stamp_ns > 20e9, timeout=120,
                 what="sim time 20 s")
        odometry.stop(signal.SIGTERM)  # gone for good
        held = wait_for(lambda: next((s for s in statuses if s.waiting_for), None), timeout=10, what="the hold")
        _out, err = mission.communicate(timeout=120)
    finally:
        mission.kill()
    # The world stood from the hold until the mission gave up 30 s later: no tick planned blind
    # (the sim steps at most to the end of the period promised before the odometry went).
    assert max(s.stamp_ns for s in statuses) <= held.stamp_ns + 100_000_000
    assert mission.returncode == 1
    assert [line for line in err.splitlines() if "error" in line] == [
        f"wheelmesh mission: error: the controller has held the world for 30 s waiting for {held.waiting_for}: "
        "is the odometry running (or waiting for odom/reset)?"]
    assert "holding the world until it comes" in mesh.services["controller"].output


def test_a_killed_marker_recorder_loses_no_marker(tmp_path, uninterrupted):
    run = FaultedRun(tmp_path)
    run.kill_at(70.0, "markers")
    status, err, summary, markers = run.finish()
    assert status == 0, err[-2000:]
    assert drive_labels(markers) == DRIVES  # each drive once: retried marks are not doubled
    assert [m["index"] for m in markers] == list(range(len(markers)))
    assert summary["markers"] == 4
    assert summary["closure"] == uninterrupted["open-loop"]["closure"]


def test_a_killed_controller_is_replaced_and_the_lap_completes(tmp_path, uninterrupted):
    run = FaultedRun(tmp_path, "--mode", "closed-loop")
    run.kill_at(60.0, "controller")
    status, err, summary, markers = run.finish()
    assert status == 0, err[-2000:]
    assert "goal(s) sent again" in err
    assert drive_labels(markers) == DRIVES
    reference = uninterrupted["closed-loop"]["closure"]
    for figure in ("true_distance_from_start_m", "odom_error_m"):
        assert abs(summary["closure"][figure] - reference[figure]) < 0.01, (figure, summary["closure"], reference)
    print(f"closed loop, controller killed: robot {summary['closure']['true_distance_from_start_m']:.4f} m "
          f"from its start (uninterrupted {reference['true_distance_from_start_m']:.4f} m)")


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the killed segment: expected
def test_a_killed_recorder_continues_in_a_new_segment_and_keeps_what_it_wrote(tmp_path):
    run = FaultedRun(tmp_path)
    # Counted once the lap is under way: the first recorder's own catch-up at its start is in.
    wait_for(lambda: run.sim_time() >= 30.0, timeout=120, what="sim time 30 s")
    caught_up = run.log_count("recorder", CAUGHT_UP)
    killed_at = run.kill_at(60.0, "recorder")
    first = run.run_dir / "mission.rrd"
    size_at_kill = first.stat().st_size
    run.wait_log("recorder", CAUGHT_UP, caught_up)  # the restarted one has fetched what it missed
    status, err, summary, _markers = run.finish()
    assert status == 0, err[-2000:]
    second = run.run_dir / "mission.1.rrd"
    assert first.stat().st_size == size_at_kill > 10_000  # never truncated
    assert verify(second).returncode == 0
    assert verify(first).returncode != 0  # killed: no footer, but its chunks read back
    before = stamps_of(first, "/world/robot")
    after = stamps_of(second, "/world/robot")
    assert before  # what was sent up to its last flush (every 0.5 s of wall time) before the kill
    ticks = set(before) | set(after)
    assert summary["final"]["stamp_ns"] in ticks
    assert_every_tick(ticks)
    print(f"recorder killed at sim time {killed_at:.1f} s: the first segment reads back up to "
          f"{max(before) * 1e-9:.1f} s, both together hold all {len(ticks)} ticks")


def test_a_restarted_sim_stops_the_mission_with_one_line(tmp_path):
    run = FaultedRun(tmp_path, "--mode", "closed-loop")
    run.kill_at(40.0, "sim")
    run.mission.wait(timeout=60)
    # `up` starts it again: a new epoch, which the odometry takes as encoders from zero.
    run.wait_log("odometry", "the simulator restarted", 0)
    status, err, _summary, _markers = run.finish()
    assert status == 1
    assert [line for line in err.splitlines() if "error" in line] == [
        next(line for line in err.splitlines() if line.startswith("wheelmesh mission: error: the simulator went away")
             and line.endswith("another run of it started (its world and time are new): run the mission again"))]
    assert "Traceback" not in err


def test_a_second_sim_for_the_same_robot_is_refused(mesh: LocalMesh):
    mesh.start_sim()
    mesh.wait_until_answering("sim")
    started = time.monotonic()
    second = run_cli("sim", "--connect", mesh.endpoint, "--listen", "tcp/127.0.0.1:0", timeout=60)
    assert second.returncode == 2
    assert "another simulator already serves robot 'diffbot'" in second.stderr
    assert second.stderr.strip().splitlines()[-1].startswith("wheelmesh sim: error: another simulator")
    assert "Traceback" not in second.stderr
    print(f"second sim refused in {time.monotonic() - started:.1f} s (process start included)")


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the killed recorder's segment
def test_chaos_one_lap_with_every_consumer_killed_once(tmp_path, uninterrupted):
    """Odometry, controller, markers and recorder each SIGKILLed once at seeded sim times."""
    rng = random.Random(12)
    victims = ["odometry", "controller", "markers", "recorder"]
    rng.shuffle(victims)
    times = sorted(rng.uniform(25, 125) for _ in victims)
    run = FaultedRun(tmp_path, "--mode", "closed-loop")
    wait_for(lambda: run.sim_time() >= 10.0, timeout=120, what="sim time 10 s")  # the first catch-up is in
    caught_up = run.log_count("recorder", CAUGHT_UP)
    for victim, at in zip(victims, times, strict=True):
        run.kill_at(at, victim)
        run.wait_answering(victim)
    run.wait_log("recorder", CAUGHT_UP, caught_up)
    status, err, summary, markers = run.finish()
    assert status == 0, err[-2000:]
    assert drive_labels(markers) == DRIVES
    reference = uninterrupted["closed-loop"]["closure"]
    assert abs(summary["closure"]["true_distance_from_start_m"] - reference["true_distance_from_start_m"]) < 0.01
    segments = sorted(run.run_dir.glob("mission*.rrd"))
    assert len(segments) == 2
    ticks = set()
    for segment in segments:
        ticks |= set(stamps_of(segment, "/world/robot"))
    assert_every_tick(ticks)
    print(f"chaos: killed {', '.join(f'{v} at {t:.0f} s' for v, t in zip(victims, times, strict=True))}; "
          f"closure {summary['closure']['true_distance_from_start_m']:.4f} m "
          f"(uninterrupted {reference['true_distance_from_start_m']:.4f} m)")


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_a_consumer_stopped_for_30_s_neither_stops_the_sim_nor_misses_a_tick_unreported(tmp_path, uninterrupted):
    run = FaultedRun(tmp_path)
    pid = service_pid("recorder", run.endpoint)
    wait_for(lambda: run.sim_time() > 30, timeout=60)
    caught_up = run.log_count("recorder", CAUGHT_UP)  # the recorder's catch-up at its start is in
    os.kill(pid, signal.SIGSTOP)
    stopped_at, wall = run.sim_time(), time.monotonic()
    try:
        time.sleep(STOP_S)
        ran = run.sim_time() - stopped_at
    finally:
        os.kill(pid, signal.SIGCONT)
    run.wait_log("recorder", CAUGHT_UP, caught_up, timeout=90)  # it noticed the gap and fetched it
    missed = run.tap.bus.request(run.tap.keys.stats("recorder"), None, ServiceStats).missed
    status, err, summary, _markers = run.finish()
    assert status == 0, err[-2000:]
    assert ran > 60  # the sim went on (the mission's lap alone is 130 s of sim time)
    assert summary["closure"] == uninterrupted["open-loop"]["closure"]
    ticks = {round(stamp * 60e-9) for segment in sorted(run.run_dir.glob("mission*.rrd"))
             for stamp in stamps_of(segment, "/world/robot")}
    missing = set(range(max(ticks) + 1)) - ticks
    # Every tick is recorded, or counted as missed: the sim keeps 600 s of sim time, and it
    # can run further than that in 30 s once the mission is over (the controller idles).
    assert len(missing) == missed.get("state rows (beyond the sim's history)", 0)
    print(f"recorder stopped {time.monotonic() - wall:.0f} s: the sim ran {ran:.0f} s of sim time meanwhile; "
          f"the recording holds {len(ticks)} ticks, {len(missing)} beyond the sim's history counted as missed")


def test_a_participant_that_stops_answering_is_dropped_from_the_barrier_not_fatal(tmp_path, uninterrupted):
    """A controller frozen (SIGSTOP) for longer than Zenoh's link lease (3 s) but within the
    lockstep timeout: its token goes, the sim holds time instead of failing, and when it
    wakes it rejoins with its goals."""
    run = FaultedRun(tmp_path, "--mode", "closed-loop")
    run.kill_at(60.0, "controller", signal.SIGSTOP)
    try:
        time.sleep(6.0)
    finally:
        os.kill(service_pid("controller", run.endpoint), signal.SIGCONT)
    status, err, summary, markers = run.finish()
    assert status == 0, err[-2000:]
    sim_log = (run.run_dir / "sim.log").read_text()
    assert "lockstep participant left: controller" in sim_log and "did not answer" not in sim_log
    assert "the same controller is back" in err
    assert drive_labels(markers) == DRIVES
    reference = uninterrupted["closed-loop"]["closure"]
    assert abs(summary["closure"]["true_distance_from_start_m"] - reference["true_distance_from_start_m"]) < 0.01


def test_a_participant_that_joins_an_emptied_barrier_again_gets_the_whole_lockstep_timeout(mesh: LocalMesh):
    """A controller back after a 40 s cut was dropped 5 ms after it joined (a CI run): the
    sim had emptied its barrier and counted the old wait for it. Now a participant that
    joins again has the whole `--lockstep-timeout` from then."""
    from shared.contract.messages import Horizon, SimInfo
    from shared.core.timebase import Timebase

    mesh.start_sim("--lockstep-timeout", "2")
    info = mesh.bus.request_when_answering(mesh.keys.sim_info, None, SimInfo, timeout=30)
    sim_log = mesh.tmp_path / "sim.log"
    horizon = mesh.bus.publisher(mesh.keys.lockstep_horizon("controller"), must_arrive=True)
    token = mesh.bus.declare_token(mesh.keys.lockstep_participant("controller"))
    wait_for(lambda: "participant joined: controller" in sim_log.read_text(), timeout=10, what="the join")
    horizon.put(Horizon(until_ns=Timebase(info.physics_hz, info.control_hz).tick_stamp_ns(1)))  # then silence
    time.sleep(0.5)
    mesh.bus.undeclare(token)  # it goes (its link cut): the barrier is empty
    wait_for(lambda: "participant left: controller" in sim_log.read_text(), timeout=10, what="the leave")
    time.sleep(3.0)  # longer than the timeout
    mesh.bus.declare_token(mesh.keys.lockstep_participant("controller"))
    wait_for(lambda: sim_log.read_text().count("participant joined: controller") == 2, timeout=10, what="the rejoin")
    joined = time.monotonic()
    wait_for(lambda: "did not answer" in sim_log.read_text(), timeout=15, what="the drop after its own bound")
    assert time.monotonic() - joined > 1.5, sim_log.read_text()[-1500:]
