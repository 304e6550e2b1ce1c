"""Real processes on loopback: start services as subprocesses, always stop them.

Each test gets its own free port for the simulator (the mesh's hub), peer mode,
multicast scouting off, and a Zenoh session of its own connected to that port.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from services.tools.supervision import ServiceProcess
from shared.contract.keys import Keys
from shared.contract.messages import (
    ControllerStatus,
    GroundTruth,
    Odometry,
    OdometryBatch,
    ServiceStats,
    SimInfo,
    StateBatch,
    odometry_rows,
    state_rows,
)
from shared.mesh.batch_history import fetch_history
from shared.mesh.bus import Bus
from shared.mesh.lockstep import LockstepParticipant
from shared.mesh.session import build_config, free_port, open_session

REPO = Path(__file__).resolve().parent.parent
# Two tests at a time (pyproject's addopts): two meshes must not each put their sim on the
# same "core of its own" (off is the default; this holds a developer's setting off too).
# Placement is tested on its own (tests/test_placement.py).
os.environ["WHEELMESH_PLACEMENT"] = "off"


class LocalMesh:
    """The test's view of a local mesh: its services and its own session."""

    def __init__(self, tmp_path: Path):
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.keys = Keys()
        self.tmp_path = tmp_path
        self.services: dict[str, ServiceProcess] = {}
        self._bus: Bus | None = None

    def start(self, name: str, *args: str, hub: bool = False) -> ServiceProcess:
        command = name.split(":")[0]
        where = ["--listen", self.endpoint] if hub else ["--connect", self.endpoint]
        service = ServiceProcess(name, [command, *where, *args], self.tmp_path / f"{name}.log")
        self.services[name] = service
        return service

    def start_sim(self, *args: str) -> ServiceProcess:
        return self.start("sim", "--lockstep", "--realtime-factor", "0", *args, hub=True)

    @property
    def bus(self) -> Bus:
        if self._bus is None:
            config = build_config(connect=[self.endpoint], listen=["tcp/127.0.0.1:0"])
            self._bus = Bus(open_session(config))
        return self._bus

    def let_time_run(self) -> None:
        """Join the lockstep sim as a participant that promises it all sim time, so time
        runs even with no other participant (odometry, markers and the recorder are none)."""
        self.bus.request_when_answering(self.keys.sim_info, None, SimInfo, timeout=30)
        LockstepParticipant(self.bus, self.keys, "test-clock").promise(10**18)

    def wait_until_answering(self, *services: str, timeout: float = 30.0) -> None:
        """Until each service answers its `<service>/stats` (it is subscribed and serving)."""
        for service in services:
            self.bus.request_when_answering(self.keys.stats(service), None, ServiceStats, timeout=timeout)

    def close(self) -> None:
        if self._bus is not None:
            self._bus.close()
        for service in self.services.values():
            service.stop()


@pytest.fixture
def mesh(tmp_path: Path) -> Iterator[LocalMesh]:
    local = LocalMesh(tmp_path)
    try:
        yield local
    finally:
        local.close()


class Tap:
    """A passive subscriber keeping every odometry and ground-truth row by stamp."""

    def __init__(self, endpoint: str):
        self.bus = Bus(open_session(build_config(connect=[endpoint])))
        self.keys = Keys()
        self.odom: dict[int, Odometry] = {}
        self.truth: dict[int, GroundTruth] = {}
        self.status: ControllerStatus | None = None
        self.bus.subscribe(self.keys.odom_batch, OdometryBatch,
                           lambda batch: self.odom.update((m.stamp_ns, m) for m in odometry_rows(batch)))
        self.bus.subscribe(self.keys.state, StateBatch,
                           lambda batch: self.truth.update((t.stamp_ns, t) for _c, _j, t in state_rows(batch)))
        self.bus.subscribe(self.keys.controller_status, ControllerStatus, lambda m: setattr(self, "status", m))

    def close(self):
        self.bus.close()


def run_cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout, stdin=subprocess.DEVNULL)


def wait_for(predicate: Callable[[], object], timeout: float = 10.0, interval: float = 0.05, what: str = ""):
    """Poll until `predicate()` is truthy; its value, or AssertionError after `timeout`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what or predicate}")


def run_up_and_mission(tmp_path: Path, *up_args: str, laps: int = 1,
                       record: bool = False) -> tuple[dict, list[Odometry], Tap]:
    """`wheelmesh up` (lockstep, as fast as possible; the recorder only if `record`) +
    `wheelmesh mission boxes`, with a tap on the mesh; the summary, the odometry stream
    of the mission, and the tap. The stream is every row from the odometry's own history,
    not the tap's: a subscriber in this (busy) process can lose the rows of a moment its
    link went down, as any Zenoh subscriber can; the services fetch such rows again, and
    so does this."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_dir = tmp_path / "run"
    up = ServiceProcess("up", ["up", "--endpoint", endpoint, "--run-dir", str(run_dir),
                               *([] if record else ["--no-record"]), "--realtime-factor", "0", *up_args],
                        tmp_path / "up.log")
    tap = None
    try:
        wait_for(lambda: "running; run directory" in up.output or not up.alive(), timeout=60, what="wheelmesh up")
        assert up.alive(), up.output[-3000:]  # it said why it stopped: at once, not after the wait
        tap = Tap(endpoint)
        mission = run_cli("mission", "boxes", "--laps", str(laps), "--connect", endpoint, "--run-dir", str(run_dir))
        assert mission.returncode == 0, mission.stderr[-3000:]
        summary = json.loads((run_dir / "summary.json").read_text())
        start, end = summary["initial"]["stamp_ns"], summary["final"]["stamp_ns"]
        stream = [row for batch in fetch_history(tap.bus, tap.keys.odom_history, OdometryBatch, start - 1, end + 1)
                  for row in odometry_rows(batch)]
    finally:
        if tap:
            tap.close()
        status = up.stop(signal.SIGINT, timeout=30)
    assert status == 0, up.output
    return summary, stream, tap


@pytest.fixture(autouse=True)
def stop_unfinished_runs() -> Iterator[None]:
    """A test that failed before `FaultedRun.finish` leaves no mesh running behind it."""
    yield
    while FaultedRun.unfinished:
        FaultedRun.unfinished.pop().abandon()


def service_pid(command: str, endpoint: str) -> int | None:
    """The pid of the `wheelmesh <command>` process of the mesh at `endpoint` (its argv
    names the endpoint), or None."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            argv = [arg.decode() for arg in (entry / "cmdline").read_bytes().split(b"\0") if arg]
        except OSError:
            continue
        if "services.cli" in argv[:-1] and argv[argv.index("services.cli") + 1] == command and endpoint in argv:
            return int(entry.name)
    return None


class FaultedRun:
    """`wheelmesh up` (lockstep, as fast as possible, restarting what dies) and a one-lap
    `wheelmesh mission boxes`, with `kill(command)` to SIGKILL a service mid-run. A run a
    failing test did not finish is stopped after it (`stop_unfinished_runs`)."""

    unfinished: list[FaultedRun] = []

    def __init__(self, tmp_path: Path, *up_args: str):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.run_dir = tmp_path / "run"
        self.up = ServiceProcess("up", ["up", "--endpoint", self.endpoint, "--run-dir", str(self.run_dir),
                                        "--realtime-factor", "0", *up_args], tmp_path / "up.log")
        wait_for(lambda: "running; run directory" in self.up.output, timeout=60, what="wheelmesh up")
        self.tap = Tap(self.endpoint)
        self.mission = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "mission", "boxes", "--laps", "1", "--connect", self.endpoint,
             "--run-dir", str(self.run_dir)], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        FaultedRun.unfinished.append(self)

    def abandon(self) -> None:
        """Stop everything of an unfinished run: the mission, the tap, `up` and its services
        (a service the test stopped with SIGSTOP is continued first, so it can exit)."""
        self.mission.kill()
        self.mission.wait()
        self.tap.close()
        for command in ("sim", "odometry", "controller", "markers", "recorder", "record"):
            if (pid := service_pid(command, self.endpoint)) is not None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGCONT)
        self.up.stop(signal.SIGINT, timeout=30)

    def sim_time(self) -> float:
        status = self.tap.status
        return status.stamp_ns * 1e-9 if status is not None and status.goals_total > 0 else 0.0

    def kill_at(self, sim_s: float, command: str, sig: int = signal.SIGKILL) -> float:
        """Send `sig` to `command` once the mission's sim time passes `sim_s`; the sim
        time it happened at."""
        wait_for(lambda: self.sim_time() >= sim_s or self.mission.poll() is not None, timeout=120,
                 what=f"sim time {sim_s} s")
        pid = service_pid(command, self.endpoint)
        assert pid is not None, f"no {command} process"
        os.kill(pid, sig)
        return self.sim_time()

    def wait_answering(self, service: str) -> None:
        self.tap.bus.request_when_answering(self.tap.keys.stats(service), None, ServiceStats, timeout=60)

    def log_count(self, service: str, text: str) -> int:
        return (self.run_dir / f"{service}.log").read_text().count(text)

    def wait_log(self, service: str, text: str, more_than: int, timeout: float = 60) -> None:
        """Until `text` is in the service's log more than `more_than` times (e.g. a restarted
        recorder's catch-up)."""
        wait_for(lambda: self.log_count(service, text) > more_than, timeout=timeout, what=text)

    def finish(self) -> tuple[int, str, dict | None, list[dict]]:
        """(mission exit status, its stderr, summary.json or None, markers.jsonl); stops it all."""
        FaultedRun.unfinished.remove(self)
        try:
            _out, err = self.mission.communicate(timeout=300)
        finally:
            self.tap.close()
            status = self.up.stop(signal.SIGINT, timeout=30)
        assert status == 0, self.up.output[-3000:]
        summary_path = self.run_dir / "summary.json"
        summary = json.loads(summary_path.read_text()) if summary_path.exists() else None
        markers = [json.loads(line) for line in (self.run_dir / "markers.jsonl").read_text().splitlines()]
        return self.mission.returncode, err, summary, markers


# The longest first: the multi-host tests run one after another on one worker (about 7
# minutes), the compose lap takes 3, and the ROS tests share one worker. Handed out first
# (xdist hands tests out in this order), they leave the rest to fill the other worker
# around them, instead of both workers waiting on them at the end.
LONGEST_FIRST = ("tests/test_hosts.py", "tests/test_compose.py", "tests/test_ros2.py")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    items.sort(key=lambda item: next((rank for rank, path in enumerate(LONGEST_FIRST)
                                      if item.nodeid.startswith(path)), len(LONGEST_FIRST)))
