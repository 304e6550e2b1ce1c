"""The ROS 2 bridge against a plain rclpy subscriber in a process of its own
(services/nodes/ros2_bridge/probe.py): the latency it adds over a Zenoh subscriber of the
same ticks (both on this host's CLOCK_MONOTONIC), p50 and p99 at 60 Hz in real time; the
`/clock` and `/odom` messages lost over N open-loop laps at real time x5 (every tick has
one of each: the stamps must follow one another); the CPU per tick of every service, the
bridge's among them. Needs the ros2 extra."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import msgspec

from services.tools.bench.meshes import CONTROL_HZ, per_tick_us, run_on_a_mesh, ticks_of
from services.tools.boxes_mission import BoxesMission
from services.tools.supervision import REPO, MeshOptions, ServiceMesh
from shared.contract.messages import Clock
from shared.contract.summary import MissionSummary
from shared.mesh.session import free_port

LATENCY_S = 20.0  # wall s of ticks at 60 Hz (real time) for the latency figures
FAST_FACTOR = 5.0  # the real-time factor of the loss count


class AddedLatency(msgspec.Struct):
    p50_us: float
    p99_us: float
    samples: int


class Ros2Bridge(msgspec.Struct):
    latency: AddedLatency
    laps: int
    realtime_factor: float
    ticks: int
    received: dict[str, int]  # by ROS topic
    lost: dict[str, int]
    cpu_us_per_tick: dict[str, float]


def unavailable_reason() -> str | None:
    """Why the bridge cannot run here (the ros2 extra not installed), or None. Asked of a
    Python of its own, as the bridge would import it: the ROS wheels set up their
    libraries when Python starts."""
    found = subprocess.run([sys.executable, "-c", "import services.nodes.ros2_bridge.ros_side"], cwd=REPO,
                           capture_output=True, text=True, timeout=120)
    if found.returncode == 0:
        return None
    lines = found.stderr.strip().splitlines()
    return f"the ros2 extra is not installed ({lines[-1] if lines else f'exit {found.returncode}'})"


def measure(laps: int) -> Ros2Bridge:
    (seen, at_60_hz), _cpu, _ = _on_a_paced_mesh(1.0, _zenoh_receive_times)
    latency = added_latency(seen, at_60_hz["/clock"])
    print(f"  ros2 latency: p50 {latency.p50_us:.0f} us, p99 {latency.p99_us:.0f} us", flush=True)

    def lap(mesh: ServiceMesh, _probe: Path) -> MissionSummary:
        return BoxesMission(mesh.bus, mesh.keys, progress=lambda _line: None).run(laps)

    (summary, received), cpu, _ = _on_a_paced_mesh(FAST_FACTOR, lap)
    ticks = ticks_of(summary)
    lost = {topic: missing_stamps([stamp for stamp, _wall in rows]) for topic, rows in received.items()}
    print(f"  ros2 over {laps} lap(s) at x{FAST_FACTOR:g}: {len(received['/clock'])} /clock and "
          f"{len(received['/odom'])} /odom received, lost {lost}", flush=True)
    return Ros2Bridge(latency=latency, laps=laps, realtime_factor=FAST_FACTOR, ticks=ticks,
                      received={topic: len(rows) for topic, rows in received.items()}, lost=lost,
                      cpu_us_per_tick=per_tick_us(cpu, ticks))


def _on_a_paced_mesh(factor: float, drive: Callable[[ServiceMesh, Path], object]) -> tuple[tuple, dict, None]:
    """The demo's services and the bridge, the sim paced at `factor`, a ROS probe
    listening while `drive(mesh, probe_output)` runs: ((its result, what the probe got),
    the CPU each service used, None)."""
    run_dir = Path(tempfile.mkdtemp(prefix="wheelmesh-bench-ros2-"))
    options = MeshOptions(endpoint=f"tcp/127.0.0.1:{free_port()}", run_dir=run_dir, realtime_factor=factor,
                          lockstep=False, record=False, ros2=True)
    output = run_dir.with_name(run_dir.name + "-probe.json")
    env = {**os.environ, "ROS_DOMAIN_ID": str(os.getpid() % 100 + 1), "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
           "ROS_LOG_DIR": str(run_dir.with_name(run_dir.name + "-ros-log"))}
    os.environ.update({name: env[name] for name in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_LOG_DIR")})

    def with_probe(mesh: ServiceMesh) -> tuple:
        probe = subprocess.Popen([sys.executable, "-m", "services.nodes.ros2_bridge.probe", str(output)], cwd=REPO,
                                 env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            probe.stdout.readline()  # "probe listening"
            time.sleep(2.0)  # discovery between the probe and the bridge (0.5-1.6 s measured)
            result = drive(mesh, output)
        finally:
            probe.send_signal(signal.SIGINT)
            probe.wait(timeout=60)
        return result, json.loads(output.read_text())

    return run_on_a_mesh(options, with_probe)


def _zenoh_receive_times(mesh: ServiceMesh, _probe: Path) -> dict[int, int]:
    """Zenoh's receive time of each tick here, for the probe's to be compared with."""
    seen: dict[int, int] = {}
    mesh.bus.subscribe(mesh.keys.clock, Clock, lambda clock: seen.setdefault(clock.stamp_ns, time.monotonic_ns()))
    time.sleep(LATENCY_S)
    return seen


def missing_stamps(stamps: list[int]) -> int:
    """Ticks between the first and the last stamp that did not arrive (60 Hz ticks)."""
    ticks = {round(stamp * CONTROL_HZ * 1e-9) for stamp in stamps}
    return max(ticks) - min(ticks) + 1 - len(ticks) if ticks else 0


def added_latency(zenoh_seen: dict[int, int], ros_rows: list[list[int]]) -> AddedLatency:
    """p50 and p99 of (ROS receive - Zenoh receive) per tick, us."""
    delays = sorted((wall - zenoh_seen[stamp]) / 1000 for stamp, wall in ros_rows if stamp in zenoh_seen)
    if not delays:
        return AddedLatency(p50_us=math.nan, p99_us=math.nan, samples=0)
    return AddedLatency(p50_us=delays[len(delays) // 2], p99_us=delays[min(len(delays) - 1, int(len(delays) * 0.99))],
                        samples=len(delays))


def print_ros2(r: Ros2Bridge) -> None:
    print("\nROS 2 bridge (a plain rclpy subscriber in its own process)")
    lat = r.latency
    print(f"  latency it adds over a Zenoh subscriber of the same ticks, 60 Hz real time: p50 {lat.p50_us:.0f} us, "
          f"p99 {lat.p99_us:.0f} us ({lat.samples} ticks)")
    print(f"  {r.laps} lap(s) at x{r.realtime_factor:g}: {r.ticks} ticks; received {r.received}; lost {r.lost}")
    print("  CPU per tick (us): " + ", ".join(f"{name} {us:.0f}" for name, us in r.cpu_us_per_tick.items()))
