"""Real processes on loopback: start services as subprocesses, always stop them.

Each test gets its own free port for the simulator (the mesh's hub), peer mode,
multicast scouting off, and a Zenoh session of its own connected to that port.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from shared.bus import Bus
from shared.keys import Keys
from shared.zenoh_session import build_config, open_session

REPO = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class ServiceProcess:
    """One `wheelmesh <command>` subprocess in its own process group."""

    def __init__(self, command: list[str], log_path: Path, env: dict[str, str] | None = None):
        self.command = command
        self.log_path = log_path
        self._log = log_path.open("wb")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", *command],
            cwd=REPO, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            start_new_session=True, env={**os.environ, **(env or {})},
        )

    @property
    def output(self) -> str:
        return self.log_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, sig: int = signal.SIGINT, timeout: float = 15.0) -> int:
        """Signal the whole group, wait, kill stragglers; the exit status."""
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, sig)
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
            except ProcessLookupError:
                pass
        self._log.close()
        return self.proc.returncode


class Mesh:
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
        service = ServiceProcess([command, *where, *args], self.tmp_path / f"{name}.log")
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

    def close(self) -> None:
        if self._bus is not None:
            self._bus.close()
        for service in self.services.values():
            service.stop()


@pytest.fixture
def mesh(tmp_path: Path) -> Iterator[Mesh]:
    local = Mesh(tmp_path)
    try:
        yield local
    finally:
        local.close()


def wait_for(predicate: Callable[[], object], timeout: float = 10.0, interval: float = 0.05, what: str = ""):
    """Poll until `predicate()` is truthy; its value, or AssertionError after `timeout`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what or predicate}")
