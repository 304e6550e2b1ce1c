"""What a role may send cannot stop a service or the clock, through real processes: bad
batches from a plain client, a flood of history reads, a pause that never ends, a forged
simulator token."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import pytest

from shared.contract.messages import Clock, ServiceStats
from shared.mesh.bus import Bus
from shared.mesh.lockstep import LockstepHold
from shared.mesh.read_queries import CPU_SHARE
from shared.mesh.session import build_config, free_port, open_session

from conftest import REPO, LocalMesh, run_cli, wait_for

pytestmark = pytest.mark.integration

COLUMNS = ("stamp_ns", "tick", "left_position", "right_position", "left_velocity", "right_velocity", "x", "y",
           "theta", "v", "omega", "command_left", "command_right", "contacts")


def state_payload(rows: int, *, short: str | None = None) -> bytes:
    """A `state` batch as a plain client would write it: `rows` rows, column `short` one short."""
    batch = {name: [[] for _ in range(rows)] if name == "contacts" else list(range(rows)) for name in COLUMNS}
    batch |= {"joints": ["left_wheel_joint", "right_wheel_joint"], "epoch": 1}
    if short:
        batch[short] = batch[short][:-1]
    return msgspec.msgpack.encode(batch)


def test_empty_and_ragged_batches_are_counted_and_skipped_and_the_lap_completes(mesh: LocalMesh, tmp_path):
    mesh.start_sim()
    for service, *args in (("odometry",), ("controller", "--mode", "closed-loop"),
                           ("markers", "--file", str(tmp_path / "markers.jsonl"))):
        mesh.start(service, *args)
    mesh.wait_until_answering("sim", "odometry", "controller", "markers")
    session = mesh.bus.session
    for _ in range(4):  # as many as took four restarts under `up` before
        session.put(mesh.keys.state, state_payload(0))
        session.put(mesh.keys.state, state_payload(5, short="x"))
        session.put(mesh.keys.odom_batch, msgspec.msgpack.encode(
            {"stamp_ns": [1, 2], "x": [0.0], "y": [0.0, 0.0], "theta": [0.0, 0.0], "v": [0.0, 0.0],
             "omega": [0.0, 0.0], "distance": [0.0, 0.0]}))
    mission = run_cli("mission", "boxes", "--laps", "1", "--connect", mesh.endpoint, "--run-dir", str(tmp_path))
    assert mission.returncode == 0, mission.stderr[-2000:]
    for service in ("odometry", "controller", "markers"):
        assert mesh.services[service].alive()
        malformed = mesh.bus.request(mesh.keys.stats(service), None, ServiceStats).malformed
        assert malformed[mesh.keys.state] == 8, malformed
    for service in ("controller", "markers"):
        assert mesh.bus.request(mesh.keys.stats(service), None, ServiceStats).malformed[mesh.keys.odom_batch] == 4


def test_a_checkpoint_with_the_wrong_covariance_is_refused_in_one_line(tmp_path):
    checkpoint = tmp_path / "odometry.checkpoint"
    checkpoint.write_text(json.dumps({"epoch": 1, "last_stamp_ns": 0, "last_tick": 0, "x": 0.0, "y": 0.0,
                                      "theta": 0.0, "v": 0.0, "omega": 0.0, "distance": 0.0, "baseline": None,
                                      "covariance": [0.0, 0.0]}))
    result = run_cli("odometry", "--checkpoint", str(checkpoint), timeout=60)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        f"wheelmesh odometry: error: --checkpoint {checkpoint} is not an odometry checkpoint: covariance has 2 "
        "entries: 6 or none"]


def test_history_readers_in_a_loop_cost_themselves_not_the_clock(mesh: LocalMesh, tmp_path):
    """Four readers asking 6000 rows in a loop through a closed-loop lap (the bench's
    flooding reader: plain zenoh-python in a process of its own): the sim's reader thread
    keeps to its share of a core (read_queries.CPU_SHARE), so the sim's own thread keeps
    the GIL; the lap completes. (The lap's time against an unflooded one is a benchmark's:
    `wheelmesh bench --only reads`.) The odometry fetches nothing. Then the reader is killed, its queries left in the
    sim's queue, and the sim stops cleanly: it used to abort (-6, "exception not rethrown"), its
    reader thread still inside Zenoh's reply as the interpreter ended."""
    sim = mesh.start_sim()
    odometry = mesh.start("odometry")
    mesh.start("controller", "--mode", "closed-loop")
    mesh.start("markers", "--file", str(tmp_path / "markers.jsonl"))
    mesh.wait_until_answering("sim", "odometry", "controller", "markers")
    flood = subprocess.Popen([sys.executable, "-m", "services.tools.bench.reads", "--flood", mesh.endpoint,
                              "--readers", "4"], cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        assert flood.stdout.readline().strip() == "open"
        started, cpu_before = time.monotonic(), reader_cpu_s(sim.proc.pid)
        mission = run_cli("mission", "boxes", "--laps", "1", "--connect", mesh.endpoint, "--run-dir", str(tmp_path))
        wall, cpu = time.monotonic() - started, reader_cpu_s(sim.proc.pid) - cpu_before
    finally:
        flood.kill()  # gone at once, its queries under way
        flood.wait(timeout=30)
    assert mission.returncode == 0, mission.stderr[-2000:]
    assert cpu > 0, "the sim's reader thread answered nothing"
    share = cpu / wall
    assert share < 3 * CPU_SHARE, f"the sim's reader thread took {share:.0%} of a core"
    assert sim.stop() == 0, sim.output[-2000:]
    # The rows a closed loop follows come in order on one key (`@lockstep/state`): the
    # odometry never fetches any, a query on the critical path that would queue behind the
    # flood (8 to 37 a lap before, each up to a reply's wait).
    assert "caught up on" not in odometry.output, odometry.output[-2000:]
    print(f"one lap with four history readers in a loop: {wall:.1f} s; the sim's reader thread took {share:.1%} "
          "of a core")


def reader_cpu_s(pid: int) -> float:
    """The CPU seconds of a process's `sim-reads` thread so far."""
    for task in Path(f"/proc/{pid}/task").iterdir():
        if (task / "comm").read_text().strip() == "sim-reads":
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
            return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    raise AssertionError(f"process {pid} has no sim-reads thread")


def test_a_pause_that_never_ends_is_dropped_after_its_bound(mesh: LocalMesh):
    sim = mesh.start_sim("--pause-timeout", "2")
    mesh.wait_until_answering("sim")
    with LockstepHold(mesh.bus, mesh.keys, "mission") as held_at:
        mesh.let_time_run()
        wait_for(lambda: "participant(s) mission held time still at tick" in sim.output, timeout=30,
                 what="the pause to be dropped")
        clocks: list[Clock] = []
        mesh.bus.subscribe(mesh.keys.clock, Clock, clocks.append)
        wait_for(lambda: clocks and clocks[-1].stamp_ns > held_at + 10**9, timeout=30, what="time to run on")


def test_a_forged_sim_token_stops_no_running_sim_and_blocks_no_restart(mesh: LocalMesh):
    sim = mesh.start_sim()
    mesh.let_time_run()  # the sim has a client
    # The forger listens too, and the restarted sim connects to it: its look for other
    # simulators at its start then sees the token (a client reconnecting to it may not yet).
    forger_endpoint = f"tcp/127.0.0.1:{free_port()}"
    forger = Bus(open_session(build_config(connect=[mesh.endpoint], listen=[forger_endpoint])))
    try:
        forger.declare_token(mesh.keys.sim_alive(1))
        wait_for(lambda: "a token of another simulator (epoch 1)" in sim.output, timeout=20, what="the token noticed")
        assert sim.alive()
        assert sim.stop(signal.SIGTERM) == 0
        again = mesh.start("sim:again", "--lockstep", "--realtime-factor", "0", "--connect", forger_endpoint,
                           hub=True)
        wait_for(lambda: "running:" in again.output or not again.alive(), timeout=30, what="the sim to start")
        assert again.alive(), again.output[-2000:]
        assert f"ignoring {mesh.keys.sim_alive(1)}: no simulator answers for it" in again.output
    finally:
        forger.close()


def test_a_second_real_sim_is_still_refused_while_a_forged_token_lives(mesh: LocalMesh):
    mesh.start_sim()
    mesh.wait_until_answering("sim")
    mesh.bus.declare_token(mesh.keys.sim_alive(1))
    second = subprocess.run([sys.executable, "-m", "services.cli", "sim", "--connect", mesh.endpoint, "--listen",
                             "tcp/127.0.0.1:0"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert second.returncode == 2
    assert "another simulator already serves robot 'diffbot'" in second.stderr


def test_a_forged_state_batch_of_another_epoch_drops_nothing_and_the_lap_completes(mesh: LocalMesh, tmp_path):
    """One `state` batch from a plain client claiming a restarted sim (another epoch),
    mid-lap in closed loop: the controller took it for a restart and dropped its goals, the
    odometry re-baselined its encoders twice, and the mission timed out after 134 s. Now
    the claim is checked (no simulator answers `sim/info` with that epoch or holds its
    `sim/alive` token), the batch is skipped and counted, and the lap completes."""
    mesh.start_sim()
    markers = tmp_path / "markers.jsonl"
    for service, *args in (("odometry",), ("controller", "--mode", "closed-loop"), ("markers", "--file", str(markers))):
        mesh.start(service, *args)
    mesh.wait_until_answering("sim", "odometry", "controller", "markers")
    mission = subprocess.Popen([sys.executable, "-m", "services.cli", "mission", "boxes", "--laps", "1", "--connect",
                                mesh.endpoint, "--run-dir", str(tmp_path)], cwd=REPO, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: markers.exists() and len(markers.read_text().splitlines()) >= 2, timeout=60,
                 what="the lap's first drive")
        forged = msgspec.msgpack.decode(state_payload(1)) | {"epoch": 424242}
        mesh.bus.session.put(mesh.keys.state, msgspec.msgpack.encode(forged))
        _out, err = mission.communicate(timeout=120)
    finally:
        mission.kill()
    assert mission.returncode == 0, err[-2000:]
    closure = json.loads((tmp_path / "summary.json").read_text())["closure"]
    assert closure["true_distance_from_start_m"] < 0.01 and closure["odom_error_m"] < 0.01, closure
    for service in ("odometry", "controller"):
        malformed = mesh.bus.request(mesh.keys.stats(service), None, ServiceStats).malformed
        assert malformed == {"state (unconfirmed epoch)": 1}, malformed
        assert "restarted" not in mesh.services[service].output
