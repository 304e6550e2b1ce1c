"""What the bench's sections run on: a mesh of the demo's services started for one
measurement, a mission driven on it, the sim's bare loop in a process of its own, and the
machine they ran on."""

from __future__ import annotations

import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

import msgspec

from services.tools.boxes_mission import BoxesMission
from services.tools.supervision import REPO, MeshOptions, ServiceMesh
from shared.contract.summary import MissionSummary
from shared.core.goal_executor import CLOSED_LOOP, DEFAULT_CONTROL_PERIOD_TICKS, OPEN_LOOP
from shared.mesh.session import free_port

CONTROL_HZ = 60
CLOSED_LOOP_PERIOD = DEFAULT_CONTROL_PERIOD_TICKS  # the controller's default


class Machine(msgspec.Struct):
    cpu: str
    cores: int | None
    python: str


def machine() -> Machine:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return Machine(cpu=cpu, cores=os.cpu_count(), python=platform.python_version())


def per_tick_us(cpu_seconds: dict[str, float], ticks: int) -> dict[str, float]:
    """Each service's CPU seconds as microseconds per tick."""
    return {name: used / ticks * 1e6 for name, used in cpu_seconds.items()}


def ticks_of(summary: MissionSummary) -> int:
    return round(summary.sim_time_s * CONTROL_HZ)


def run_on_a_mesh(options: MeshOptions, drive: Callable[[ServiceMesh], object],
                  then: Callable[[ServiceMesh, object], object] | None = None) -> tuple[object, dict, object]:
    """Every service of `options` started, `drive(mesh)` run, `then(mesh, result)` asked
    before everything stops: the result, the CPU seconds each service used for the drive,
    and what `then` returned. The run directory goes, unless a service died (its log stays)."""
    mesh = ServiceMesh(options)
    mesh.start()
    try:
        mesh.wait_ready()
        mesh.watch()
        cpu_before = mesh.cpu_seconds()
        result = drive(mesh)
        cpu = {name: used - cpu_before.get(name, 0.0) for name, used in mesh.cpu_seconds().items()}
        asked = then(mesh, result) if then is not None else None
        if mesh.died is not None:
            raise mesh.died
    finally:
        mesh.stop()
    shutil.rmtree(options.run_dir, ignore_errors=True)
    return result, cpu, asked


def mission_on_a_mesh(laps: int, mode: str = OPEN_LOOP, secure: str | None = None, *, placement: bool,
                      record: bool = True, sim_args: tuple[str, ...] = (), params: str | None = None,
                      then: Callable[[ServiceMesh, MissionSummary], object] | None = None,
                      ) -> tuple[MissionSummary, dict, object]:
    """Every service started (the sim's stepping thread on a core of its own if
    `placement`), the laps driven in lockstep as fast as possible, `then(mesh, summary)`
    asked before everything stops: the summary, the CPU seconds each service used for the
    mission, and what `then` returned."""
    options = MeshOptions(endpoint=f"{'tls' if secure else 'tcp'}/127.0.0.1:{free_port()}",
                          run_dir=Path(tempfile.mkdtemp(prefix="wheelmesh-bench-")),
                          realtime_factor=0.0, control_mode=mode, secure=secure, record=record,
                          sim_args=list(sim_args), params=params, placement=placement,
                          control_period=CLOSED_LOOP_PERIOD if mode == CLOSED_LOOP else None)
    return run_on_a_mesh(options, lambda mesh: BoxesMission(mesh.bus, mesh.keys, progress=lambda _line: None)
                         .run(laps), then)


def bare_loop(*args: str) -> bytes:
    """The sim's bare loop (services/nodes/sim/bare_loop.py) in a process of its own: the
    JSON line it printed."""
    result = subprocess.run([sys.executable, "-m", "services.nodes.sim.bare_loop", *args], cwd=REPO,
                            capture_output=True, check=True, stdin=subprocess.DEVNULL)
    return result.stdout


def bare_loop_wall_s(*args: str) -> float:
    return json.loads(bare_loop(*args))["wall_s"]
