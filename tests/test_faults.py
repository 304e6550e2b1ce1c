"""Bad input and a blocked robot, through real processes: what enters is checked there,
and a goal that cannot be reached ends the mission with one line."""

from __future__ import annotations

import re
import signal
import threading
import time

import pytest

from shared.contract.messages import ResetReply, ResetRequest, ServiceStats
from shared.mesh.bus import MAX_PAYLOAD_BYTES, RequestError

from conftest import LocalMesh, free_port, run_cli, wait_for

pytestmark = pytest.mark.integration


def test_a_payload_above_the_limit_is_dropped_before_decoding_and_counted(mesh: LocalMesh):
    mesh.start_sim()
    mesh.start("odometry")
    mesh.wait_until_answering("sim", "odometry")
    sent = 0

    def counted() -> ServiceStats | None:
        # Put again until one is counted: a put made while the test's session and the
        # odometry are still linking can find no subscriber (it is lost, not counted).
        nonlocal sent
        mesh.bus.session.put(mesh.keys.state, bytes(MAX_PAYLOAD_BYTES + 1))
        sent += 1
        stats = mesh.bus.request(mesh.keys.stats("odometry"), None, ServiceStats)
        return stats if stats.malformed else None

    stats = wait_for(counted, timeout=10, interval=0.5, what="the odometry's count")
    assert list(stats.malformed) == [f"{mesh.keys.state} (oversized)"]
    assert 1 <= stats.malformed[f"{mesh.keys.state} (oversized)"] <= sent
    assert mesh.services["odometry"].alive()


def test_a_robot_that_drives_into_a_box_ends_the_demo_with_one_line_naming_it(tmp_path):
    started = time.monotonic()
    demo = run_cli("demo", "--laps", "1", "--mode", "closed-loop", "--no-record",
                   "--endpoint", f"tcp/127.0.0.1:{free_port()}", "--run-dir", str(tmp_path / "run"),
                   # 2 % off nominal, turning the other way: it curves into box_north on leg 2
                   "--sim-arg=--true-radius-left=0.049", "--sim-arg=--true-radius-right=0.051",
                   "--sim-arg=--true-separation=0.3264")
    assert demo.returncode == 1
    (error,) = [line for line in demo.stderr.splitlines() if "error" in line]
    assert re.fullmatch(r"wheelmesh demo: error: the controller aborted the mission: goal 1 \(lap 1 leg 2\) made no "
                        r"progress for 5 s of sim time \(at \d+\.\d s\); touching box_north", error), error
    print(f"stalled goal reported in {time.monotonic() - started:.1f} s of wall time")


def test_a_reset_the_sim_answers_after_the_timeout_is_asked_again_not_an_error(mesh: LocalMesh):
    """A sim that has not answered a reset when the query's timeout passes (a loaded host;
    here one stopped 3 s) gives Zenoh's error reply `Timeout`, which ended a mission at its
    setup. Now the reset is asked again, each attempt waiting longer, until its deadline."""
    sim = mesh.start_sim()
    mesh.wait_until_answering("sim")
    outcome: dict = {}

    def reset() -> None:
        try:
            outcome["reply"] = mesh.bus.request_when_answering(
                mesh.keys.sim_reset, ResetRequest(x=0.5, request_id="late-reset"), ResetReply, timeout=30)
        except RequestError as exc:
            outcome["error"] = str(exc)

    sim.send_signal(signal.SIGSTOP)
    asking = threading.Thread(target=reset)
    asking.start()
    time.sleep(3.0)  # past the first attempt's 2 s
    sim.send_signal(signal.SIGCONT)
    asking.join(timeout=30)
    assert "error" not in outcome, outcome["error"]
    assert outcome["reply"].x == pytest.approx(0.5, abs=1e-3)
    assert sim.output.count("placed at") == 1, sim.output


def test_the_same_reset_asked_twice_is_applied_once(mesh: LocalMesh):
    """A retry carries its first attempt's request id: the sim answers it with the first
    reply and does not place the robot (or build a fresh world) again; time ran between
    the two, and a reset without an id is applied each time."""
    sim = mesh.start_sim()
    mesh.let_time_run()
    request = ResetRequest(x=0.5, fresh_physics=True, request_id="once")
    first = mesh.bus.request(mesh.keys.sim_reset, request, ResetReply)
    wait_for(lambda: mesh.bus.request(mesh.keys.sim_reset, ResetRequest(x=0.2), ResetReply).stamp_ns > first.stamp_ns,
             timeout=10, what="time to run")
    again = mesh.bus.request(mesh.keys.sim_reset, request, ResetReply)
    assert again == first
    assert "reset once asked again, applied once" in sim.output
    assert sim.output.count("in a fresh world") == 1, sim.output
