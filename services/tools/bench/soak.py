"""Soak: every service's resident memory over a long open-loop mission (40 laps by
default, about 5,000 s of sim time), the recorders on, lockstep as fast as it goes. Each
service's RSS is read from /proc every couple of seconds; a service's growth is the slope
of a straight line through the second half of its samples (the first half holds start-up:
imports, the first allocations), given per hour of sim time, the unit a user's run lasts."""

from __future__ import annotations

import tempfile
import threading
import time
from pathlib import Path

import msgspec
import numpy as np

from services.tools.bench.meshes import run_on_a_mesh
from services.tools.boxes_mission import BoxesMission
from services.tools.supervision import MeshOptions, ServiceMesh
from shared.mesh.session import free_port

SAMPLE_EVERY_S = 2.0


class ServiceMemory(msgspec.Struct):
    name: str
    first_mb: float  # at the first sample, once the mission has begun
    last_mb: float
    peak_mb: float
    growth_mb_per_sim_hour: float  # the second half's slope


class Soak(msgspec.Struct):
    laps: int
    sim_time_s: float
    wall_s: float
    samples: int
    services: list[ServiceMemory]


def rss_mb(pid: int) -> float | None:
    """A process's resident memory, MB (None if it is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def sample_memory(mesh: ServiceMesh, done: threading.Event, rows: list[tuple[float, dict[str, float]]]) -> None:
    """(wall s, RSS MB by service) every SAMPLE_EVERY_S until `done`."""
    started = time.monotonic()
    while not done.is_set():
        found = {name: rss_mb(service.proc.pid) for name, service in mesh.services.items()}
        rows.append((time.monotonic() - started, {name: mb for name, mb in found.items() if mb is not None}))
        done.wait(SAMPLE_EVERY_S)


def growth_per_sim_hour(samples: list[tuple[float, float]], sim_per_wall: float) -> float:
    """MB per hour of sim time: the slope of the second half of (wall s, MB)."""
    half = samples[len(samples) // 2:]
    if len(half) < 2:
        return float("nan")
    wall, mb = np.array(half).T
    return float(np.polyfit(wall, mb, 1)[0]) / sim_per_wall * 3600.0


def measure(laps: int = 40, run_dir: Path | None = None) -> Soak:
    options = MeshOptions(endpoint=f"tcp/127.0.0.1:{free_port()}",
                          run_dir=run_dir or Path(tempfile.mkdtemp(prefix="wheelmesh-bench-soak-")),
                          realtime_factor=0.0, record=True)
    rows: list[tuple[float, dict[str, float]]] = []

    def drive(mesh: ServiceMesh):
        done = threading.Event()
        sampler = threading.Thread(target=sample_memory, args=(mesh, done, rows), daemon=True)
        sampler.start()
        try:
            return BoxesMission(mesh.bus, mesh.keys, progress=lambda _line: None).run(laps)
        finally:
            done.set()
            sampler.join()

    summary, _cpu, _ = run_on_a_mesh(options, drive)
    sim_per_wall = summary.sim_time_s / summary.wall_time_s
    services = []
    for name in sorted({name for _, found in rows for name in found}):
        series = [(wall, found[name]) for wall, found in rows if name in found]
        services.append(ServiceMemory(name=name, first_mb=series[0][1], last_mb=series[-1][1],
                                      peak_mb=max(mb for _, mb in series),
                                      growth_mb_per_sim_hour=growth_per_sim_hour(series, sim_per_wall)))
    return Soak(laps=laps, sim_time_s=summary.sim_time_s, wall_s=summary.wall_time_s, samples=len(rows),
                services=services)


def print_soak(s: Soak) -> None:
    print(f"\nsoak: {s.laps} open-loop laps, {s.sim_time_s:.0f} s of sim time in {s.wall_s:.0f} s, "
          f"resident memory sampled {s.samples} times")
    print(f"{'service':<12}{'first MB':>10}{'last MB':>9}{'peak MB':>9}{'MB per sim hour':>17}")
    for m in s.services:
        print(f"{m.name:<12}{m.first_mb:>10.1f}{m.last_mb:>9.1f}{m.peak_mb:>9.1f}{m.growth_mb_per_sim_hour:>17.1f}")
