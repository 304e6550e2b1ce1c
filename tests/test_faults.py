"""Bad input and a blocked robot, through real processes: what enters is checked there,
and a goal that cannot be reached ends the mission with one line."""

from __future__ import annotations

import re
import time

import pytest

from shared.contract.messages import ServiceStats
from shared.mesh.bus import MAX_PAYLOAD_BYTES

from conftest import LocalMesh, free_port, run_cli, wait_for

pytestmark = pytest.mark.integration


def test_a_payload_above_the_limit_is_dropped_before_decoding_and_counted(mesh: LocalMesh):
    mesh.start_sim()
    mesh.start("odometry")
    mesh.wait_until_answering("sim", "odometry")
    mesh.bus.session.put(mesh.keys.state, bytes(MAX_PAYLOAD_BYTES + 1))
    stats = wait_for(lambda: (s := mesh.bus.request(mesh.keys.stats("odometry"), None, ServiceStats)).malformed
                     and s, timeout=10, what="the odometry's count")
    assert stats.malformed == {f"{mesh.keys.state} (oversized)": 1}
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
