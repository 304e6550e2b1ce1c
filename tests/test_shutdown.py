"""Failing fast and stopping promptly: every service obeys SIGINT/SIGTERM within 1 s at
every stage of its life, and the tools that start services say which one failed, in its
own words, and stop the rest."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from services.tools.supervision import ServiceProcess
from shared.contract.messages import Goal, GoalsReply, GoalsRequest
from shared.mesh.lockstep import LockstepParticipant
from shared.mesh.session import free_port, wait_for_links_to_settle
from shared.mesh.supervisor_watch import supervisor_alive

from conftest import REPO, LocalMesh, wait_for

pytestmark = pytest.mark.integration
PROMPT_S = 1.0  # the promise: a signalled service is gone within this


def stop_time(service: ServiceProcess, sig: int = signal.SIGINT) -> tuple[float, int]:
    """(wall seconds from the signal to the exit, exit status)."""
    start = time.monotonic()
    service.send_signal(sig)
    status = service.wait(timeout=20)
    elapsed = time.monotonic() - start
    print(f"{service.name}: {signal.Signals(sig).name} -> exit {status} in {elapsed:.3f} s")
    return elapsed, status


def test_a_service_waiting_for_its_first_link_stops_at_once(mesh: LocalMesh):
    nowhere = f"tcp/127.0.0.1:{free_port()}"  # nothing listens: the hub is not up
    odometry = ServiceProcess("odometry", ["odometry", "--connect", nowhere], mesh.tmp_path / "odometry.log")
    mesh.services["odometry"] = odometry
    wait_for(lambda: "for a first link" in odometry.output, timeout=30, what="the first-link wait")
    elapsed, status = stop_time(odometry)
    assert status == 0 and elapsed < PROMPT_S


def test_a_client_waiting_for_its_router_stops_at_once(mesh: LocalMesh):
    nowhere = f"tcp/127.0.0.1:{free_port()}"
    controller = ServiceProcess("controller", ["controller", "--zenoh-mode", "client", "--connect", nowhere],
                                mesh.tmp_path / "controller.log")
    mesh.services["controller"] = controller
    wait_for(lambda: "opening the Zenoh session" in controller.output, timeout=30, what="the session to open")
    time.sleep(0.5)  # inside zenoh.open, which waits up to 30 s for the router
    elapsed, status = stop_time(controller, signal.SIGTERM)
    assert status == 0 and elapsed < PROMPT_S


@pytest.mark.parametrize("delay_s", [0.0, 0.05, 0.15, 0.3, 0.6, 1.0, 1.5])
def test_a_stop_at_any_moment_of_start_up_is_a_clean_exit(tmp_path, delay_s: float):
    """As a supervisor stops what it started a moment ago: while the interpreter starts,
    while the modules load, inside zenoh.open (a client waiting for its router), each gives
    exit 0 without a traceback (before: KeyboardInterrupt tracebacks from inside imports,
    exit -2 or 130, and a SIGABRT from a thread torn down inside Zenoh)."""
    nowhere = f"tcp/127.0.0.1:{free_port()}"
    service = ServiceProcess("controller", ["controller", "--zenoh-mode", "client", "--connect", nowhere],
                             tmp_path / "controller.log")
    try:
        time.sleep(delay_s)
        elapsed, status = stop_time(service, signal.SIGTERM if int(delay_s * 100) % 2 else signal.SIGINT)
        if status is None:  # where it hangs, into its log (services/cli.py registers SIGUSR1)
            service.send_signal(signal.SIGUSR1)
            time.sleep(1.0)
    finally:
        service.stop(signal.SIGKILL, timeout=5)
    assert status == 0, service.output[-6000:]
    assert "Traceback" not in service.output and "FATAL" not in service.output, service.output[-2000:]
    assert elapsed < PROMPT_S + 0.5  # the interpreter may still be loading its modules


def test_links_that_keep_changing_do_not_hold_a_stop_back():
    class Churning:  # a session whose set of peers changes every time it is asked
        count = 0

        @property
        def info(self):
            self.count += 1
            return type("Info", (), {"peers_zid": lambda _s: [self.count], "routers_zid": lambda _s: []})()

    stop = threading.Event()
    threading.Timer(0.2, stop.set).start()
    start = time.monotonic()
    assert wait_for_links_to_settle(Churning(), timeout=30.0, stop=stop) is False
    assert time.monotonic() - start < 0.2 + 0.1


def test_a_sim_waiting_in_lockstep_and_an_idle_participant_stop_at_once(mesh: LocalMesh):
    sim = mesh.start_sim("--lockstep-timeout", "60")
    odometry = mesh.start("odometry")
    mesh.wait_until_answering("odometry")
    LockstepParticipant(mesh.bus, mesh.keys, "sleepy")  # joins, never answers: the sim waits
    wait_for(lambda: "participant joined: sleepy" in sim.output, timeout=20, what="the sim to wait")
    elapsed, status = stop_time(odometry, signal.SIGTERM)  # idle: no tick comes
    assert status == 0 and elapsed < PROMPT_S
    elapsed, status = stop_time(sim)
    assert status == 0 and elapsed < PROMPT_S


def test_a_controller_with_a_mark_request_unanswered_stops_at_once(mesh: LocalMesh):
    """(Mark requests do not block the controller's loop: it sends them and goes on.)"""
    mesh.start_sim()
    controller = mesh.start("controller")
    mesh.wait_until_answering("controller")
    held: list[zenoh.Query] = []  # a markers service that never answers
    mesh.bus.session.declare_queryable(mesh.keys.markers_mark, held.append)
    mesh.bus.request(mesh.keys.controller_goals, GoalsRequest(goals=[Goal(x=0.15, y=0.0)]), GoalsReply)
    wait_for(lambda: held, timeout=30, what="the controller's mark request")
    elapsed, status = stop_time(controller)
    assert status == 0 and elapsed < PROMPT_S


def test_a_mission_waiting_for_the_controller_stops_at_once(mesh: LocalMesh):
    mesh.start_sim()
    mission = mesh.start("mission", "boxes", "--laps", "1", "--run-dir", str(mesh.tmp_path))
    wait_for(lambda: re.search(r"session \w+ open", mission.output), timeout=30, what="the mission's session")
    time.sleep(0.5)  # waiting for the controller's status, which never comes
    elapsed, status = stop_time(mission)
    assert status == 130 and elapsed < PROMPT_S


def test_a_service_whose_hub_was_killed_closes_its_session_at_once(mesh: LocalMesh):
    sim = mesh.start_sim()
    odometry = mesh.start("odometry")
    mesh.wait_until_answering("odometry")
    sim.stop(signal.SIGKILL)
    elapsed, status = stop_time(odometry, signal.SIGTERM)
    assert status == 0 and elapsed < PROMPT_S
    assert "session closed" in odometry.output


def run_tool(*args: str, timeout: float = 60) -> tuple[subprocess.CompletedProcess, float]:
    start = time.monotonic()
    result = subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=REPO, capture_output=True,
                            text=True, timeout=timeout, stdin=subprocess.DEVNULL)
    elapsed = time.monotonic() - start
    print(f"wheelmesh {' '.join(args)}: exit {result.returncode} in {elapsed:.2f} s")
    return result, elapsed


@pytest.mark.parametrize("tool", [
    ["demo", "--laps", "1"],
    ["up"],
    ["calibrate", "--runs", "3"],
])
def test_a_wrong_sim_flag_fails_the_tool_within_seconds_naming_the_flag(tool, tmp_path):
    extra = [] if tool[0] == "calibrate" else ["--endpoint", f"tcp/127.0.0.1:{free_port()}", "--run-dir",
                                               str(tmp_path / "run")]
    if tool[0] == "calibrate":
        extra = ["--log-dir", str(tmp_path), "--output", str(tmp_path / "calibration.toml")]
    result, elapsed = run_tool(*tool, *extra, "--sim-arg=--bogus")
    # Seconds, not the 60 s a readiness wait would take: 3-6 s alone, up to 13 s measured
    # with another test beside it on 2 cores.
    assert result.returncode == 1 and elapsed < 25
    error = [line for line in result.stderr.splitlines() if line.startswith(f"wheelmesh {tool[0]}: error:")]
    assert len(error) == 1 and "service sim exited with status 2" in error[0]
    assert "unrecognized arguments: --bogus" in error[0]
    if tool[0] != "calibrate":  # the services it started are all gone, none killed
        logs = {p.stem: p.read_text() for p in (tmp_path / "run").glob("*.log")}
        assert "sim" in logs and "did not stop within" not in result.stderr


def test_up_starts_a_service_that_dies_again(tmp_path):
    up = ServiceProcess("up", ["up", "--endpoint", f"tcp/127.0.0.1:{free_port()}", "--run-dir", str(tmp_path / "run"),
                               "--no-record"], tmp_path / "up.log")
    try:
        wait_for(lambda: "running; run directory" in up.output, timeout=60, what="wheelmesh up")
        odometry_pid = int(re.search(r"odometry pid (\d+)", up.output).group(1))
        subprocess.run(["kill", "-9", str(odometry_pid)], check=True)
        wait_for(lambda: "service odometry exited with status -9" in up.output, timeout=10, what="the restart")
        assert "starting it again in 0.2 s (restart 1 of 3)" in up.output
        wait_for(lambda: len(re.findall(r"session \w+ open", (tmp_path / "run" / "odometry.log").read_text())) == 2,
                 timeout=30, what="the odometry's second start")
        assert up.alive()
    finally:
        status = up.stop(signal.SIGINT)
    assert status == 0


def test_up_reports_a_service_that_dies_under_it_and_stops_the_rest(tmp_path):
    run_dir = tmp_path / "run"
    up = ServiceProcess("up", ["up", "--endpoint", f"tcp/127.0.0.1:{free_port()}", "--run-dir", str(run_dir),
                               "--no-record", "--restarts", "0"], tmp_path / "up.log")
    try:
        wait_for(lambda: "running; run directory" in up.output, timeout=60, what="wheelmesh up")
        odometry_pid = int(re.search(r"odometry pid (\d+)", up.output).group(1))
        start = time.monotonic()
        subprocess.run(["kill", "-9", str(odometry_pid)], check=True)
        status = up.wait(timeout=20)
        elapsed = time.monotonic() - start
        print(f"up after its odometry was killed: exit {status} in {elapsed:.2f} s")
    finally:
        up.stop(signal.SIGINT)
    assert status == 1 and elapsed < 3
    assert "wheelmesh up: error: service odometry exited with status -9" in up.output


def test_the_services_of_an_up_killed_with_sigkill_stop_within_seconds(tmp_path):
    # Its services run in sessions of their own: nothing but their own watch stops them.
    run_dir = tmp_path / "run"
    up = ServiceProcess("up", ["up", "--endpoint", f"tcp/127.0.0.1:{free_port()}", "--run-dir", str(run_dir),
                               "--no-record"], tmp_path / "up.log")
    services: dict[str, int] = {}
    try:
        wait_for(lambda: "running; run directory" in up.output, timeout=60, what="wheelmesh up")
        services = {name: int(pid) for name, pid in re.findall(r"(\w+) pid (\d+)", up.output)}
        assert {"sim", "odometry", "controller", "markers"} <= set(services)
        up.send_signal(signal.SIGKILL)
        assert up.wait(timeout=10) == -signal.SIGKILL
        killed = time.monotonic()
        wait_for(lambda: not any(supervisor_alive(pid) for pid in services.values()), timeout=15,
                 what="every service of the killed up gone")
        print(f"the services of a SIGKILLed up stopped within {time.monotonic() - killed:.2f} s")
    finally:
        for pid in services.values():  # (on failure: nothing left running behind the test)
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        up.stop(None, timeout=1)
    for name in services:
        assert "the supervisor that started this service" in (run_dir / f"{name}.log").read_text(), name
