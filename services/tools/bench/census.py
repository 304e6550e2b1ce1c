"""The delivery census: what every service puts and receives per tick over one closed-loop
lap, counted by the bus itself (`<service>/stats`: `published`, `received`), read before and
after the lap so that start-up is left out. A delivery is one sample handed to one
subscription; on 2 cores each wakes its receiver, so the census is where a regression in
the mesh's cost shows first, as a number."""

from __future__ import annotations

import tempfile
from pathlib import Path

import msgspec

from services.tools.bench.meshes import CLOSED_LOOP_PERIOD, run_on_a_mesh, ticks_of
from services.tools.boxes_mission import BoxesMission
from services.tools.supervision import MeshOptions, ServiceMesh
from shared.contract.messages import ServiceStats
from shared.core.goal_executor import CLOSED_LOOP
from shared.mesh.session import free_port


class KeyCensus(msgspec.Struct):
    key: str  # under wheelmesh/<robot>/
    puts_per_tick: float
    deliveries_per_tick: float
    receivers: dict[str, float]  # service -> deliveries per tick


class Census(msgspec.Struct):
    laps: int
    mode: str
    ticks: int
    keys: list[KeyCensus]
    puts_per_tick: float
    deliveries_per_tick: float


def _all_stats(mesh: ServiceMesh) -> dict[str, ServiceStats]:
    found = mesh.bus.request_all(f"{mesh.keys.prefix}/*/stats", None, ServiceStats, timeout=5.0)
    return {stats.service: stats for stats in found}


def _difference(after: dict[str, int], before: dict[str, int]) -> dict[str, int]:
    return {key: count - before.get(key, 0) for key, count in after.items() if count - before.get(key, 0)}


def measure(laps: int = 1) -> Census:
    options = MeshOptions(endpoint=f"tcp/127.0.0.1:{free_port()}",
                          run_dir=Path(tempfile.mkdtemp(prefix="wheelmesh-bench-census-")),
                          realtime_factor=0.0, control_mode=CLOSED_LOOP, control_period=CLOSED_LOOP_PERIOD)
    counted: dict[str, tuple[ServiceStats, ServiceStats]] = {}
    prefixes: list[str] = []

    def drive(mesh: ServiceMesh):
        prefixes.append(f"{mesh.keys.prefix}/")
        before = _all_stats(mesh)
        summary = BoxesMission(mesh.bus, mesh.keys, progress=lambda _line: None).run(laps)
        after = _all_stats(mesh)
        counted.update({name: (before.get(name, ServiceStats(service=name, received={}, malformed={})), stats)
                        for name, stats in after.items()})
        return summary

    summary, _cpu, _ = run_on_a_mesh(options, drive)
    ticks = ticks_of(summary)
    prefix = prefixes[0]
    puts: dict[str, int] = {}
    deliveries: dict[str, dict[str, int]] = {}
    for name, (before, after) in counted.items():
        for key, count in _difference(after.published, before.published).items():
            puts[key] = puts.get(key, 0) + count
        for key, count in _difference(after.received, before.received).items():
            deliveries.setdefault(key, {})[name] = count
    keys = []
    for key in sorted(set(puts) | set(deliveries), key=lambda k: -sum(deliveries.get(k, {}).values())):
        receivers = deliveries.get(key, {})
        keys.append(KeyCensus(key=key.removeprefix(prefix), puts_per_tick=puts.get(key, 0) / ticks,
                              deliveries_per_tick=sum(receivers.values()) / ticks,
                              receivers={name: count / ticks for name, count in sorted(receivers.items())}))
    return Census(laps=laps, mode=CLOSED_LOOP, ticks=ticks, keys=keys, puts_per_tick=sum(puts.values()) / ticks,
                  deliveries_per_tick=sum(k.deliveries_per_tick for k in keys))


def print_census(c: Census) -> None:
    print(f"\ndelivery census: one {c.mode} lap ({c.ticks} ticks), per tick, counted by each service's bus")
    print(f"{'key':<28}{'puts':>7}{'deliveries':>12}  to")
    for k in c.keys:
        receivers = ", ".join(f"{name} {per:.2f}" for name, per in k.receivers.items())
        print(f"{k.key:<28}{k.puts_per_tick:>7.2f}{k.deliveries_per_tick:>12.2f}  {receivers}")
    print(f"{'all':<28}{c.puts_per_tick:>7.2f}{c.deliveries_per_tick:>12.2f}")
