"""`wheelmesh bench`: where wheelmesh stands, measured side by side in one run.

1. Mesh overhead: wall time of N laps through the full mesh in lockstep (every service
   of `wheelmesh demo`, recorder included) against an in-process loop that steps the
   same world with the same controller and the same odometry math for the same number
   of physics steps (services/nodes/sim/bare_loop.py, a process of its own).
2. Messaging: throughput and latency of the typed publish/subscribe (shared/mesh/bus.py, a
   joint-state message) against bare zenoh-python with raw bytes of the same size.
3. Odometry accuracy on one joint-state stream of a ten-lap mission: the seed's method
   (Euler on wheel velocities sampled by a 20 Hz timer) against ours (exact arc on
   encoder positions).
4. Cost growth: mesh wall time per simulated second against the control rate and the
   number of laps, with the slope of a linear fit.
Prints a table and writes bench.json. Not part of the tests: figures, not pass/fail.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import queue
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import zenoh

from services.tools.boxes_mission import BoxesMission
from shared.contract.messages import JointStates
from shared.mesh.bus import Bus
from shared.mesh.service import ConfigError
from shared.mesh.session import build_config, free_port, open_session
from shared.mesh.supervision import REPO, MeshOptions, ServiceMesh


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--laps", default="1,2,5,10", help="lap counts for the overhead and growth runs")
    parser.add_argument("--rates", default="30,60,120,240", help="control rates (Hz) for the growth runs, 1 lap")
    parser.add_argument("--messages", type=int, default=20000, help="messages per throughput run")
    parser.add_argument("--pings", type=int, default=2000, help="round trips per latency run")
    parser.add_argument("--output", type=Path, default=Path("bench.json"))


def run(args: argparse.Namespace) -> int:
    try:
        laps = [int(v) for v in args.laps.split(",")]
        rates = [int(v) for v in args.rates.split(",")]
    except ValueError as exc:
        raise ConfigError(f"--laps and --rates take comma-separated integers: {exc}") from exc
    if any(r <= 0 or 240 % r for r in rates) or any(n < 1 for n in laps):
        raise ConfigError("--rates must divide 240 Hz and --laps be positive")
    results: dict = {"machine": machine()}
    print(f"machine: {results['machine']['cpu']}, {results['machine']['cores']} cores", flush=True)
    results["messaging"] = messaging(args.messages, args.pings)
    print_messaging(results["messaging"])
    results["laps"] = [mesh_against_bare(n, 60) for n in laps]
    results["rates"] = [mesh_against_bare(1, rate) for rate in rates if rate != 60] + \
        [row for row in results["laps"] if row["laps"] == 1]
    results["rates"].sort(key=lambda row: row["control_hz"])
    print_overhead(results)
    results["growth"] = growth(results)
    print_growth(results["growth"])
    results["odometry"] = odometry_accuracy(max(10, max(laps)))
    print_odometry(results["odometry"])
    args.output.write_text(json.dumps(results, indent=2) + "\n")
    print(f"\nwrote {args.output}")
    return 0


def machine() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version()}


# -- 1 and 4: the mesh against the bare loop -------------------------------------------------


def mesh_against_bare(laps: int, control_hz: int) -> dict:
    run_dir = Path(tempfile.mkdtemp(prefix="wheelmesh-bench-"))
    options = MeshOptions(endpoint=f"tcp/127.0.0.1:{free_port()}", run_dir=run_dir, realtime_factor=0.0,
                          sim_args=[f"--control-hz={control_hz}"])
    mesh = ServiceMesh(options)
    mesh.start()
    try:
        mesh.wait_ready()
        mesh.watch()
        summary = BoxesMission(mesh.bus, mesh.keys, progress=lambda _line: None).run(laps)
        if mesh.died is not None:
            raise mesh.died  # its log stays in run_dir
    finally:
        mesh.stop()
    shutil.rmtree(run_dir, ignore_errors=True)
    ticks = round(summary.sim_time_s * control_hz)
    bare_s = bare_loop("overhead", f"--laps={laps}", f"--control-hz={control_hz}", f"--ticks={ticks}")["wall_s"]
    row = {"laps": laps, "control_hz": control_hz, "sim_time_s": summary.sim_time_s, "ticks": ticks,
           "mesh_wall_s": summary.wall_time_s, "bare_wall_s": bare_s,
           "ratio": summary.wall_time_s / bare_s,
           "mesh_wall_per_sim_s": summary.wall_time_s / summary.sim_time_s}
    print(f"  {laps} lap(s) at {control_hz} Hz: mesh {row['mesh_wall_s']:.1f} s, bare {bare_s:.1f} s", flush=True)
    return row


def bare_loop(*args: str) -> dict:
    """The sim's bare loop (services/nodes/sim/bare_loop.py), in a process of its own."""
    result = subprocess.run([sys.executable, "-m", "services.nodes.sim.bare_loop", *args], cwd=REPO,
                            capture_output=True, text=True, check=True, stdin=subprocess.DEVNULL)
    return json.loads(result.stdout)


def growth(results: dict) -> dict:
    def fit(xs, ys):
        if len(set(xs)) < 2:
            return {"slope": float("nan"), "intercept": float("nan"), "r2": float("nan")}
        slope, intercept = np.polyfit(xs, ys, 1)
        predicted = np.polyval([slope, intercept], xs)
        ss_res = float(np.sum((np.asarray(ys) - predicted) ** 2))
        ss_tot = float(np.sum((np.asarray(ys) - np.mean(ys)) ** 2)) or 1.0
        return {"slope": float(slope), "intercept": float(intercept), "r2": 1.0 - ss_res / ss_tot}

    laps = results["laps"]
    rates = results["rates"]
    return {
        "wall_s_per_lap": fit([r["laps"] for r in laps], [r["mesh_wall_s"] for r in laps]),
        "wall_per_sim_s_per_hz": fit([r["control_hz"] for r in rates], [r["mesh_wall_per_sim_s"] for r in rates]),
    }


# -- 2: messaging ------------------------------------------------------------------------------


def _sessions() -> tuple[zenoh.Session, zenoh.Session]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    publisher = open_session(build_config(listen=[endpoint], hub=True))
    subscriber = open_session(build_config(connect=[endpoint]))
    time.sleep(0.5)
    return publisher, subscriber


def _joint_states(i: int) -> JointStates:
    return JointStates(stamp_ns=i * 16_666_667, name=["left_wheel_joint", "right_wheel_joint"],
                       position=[0.001 * i, 0.002 * i], velocity=[3.0, 3.0])


def messaging(count: int, pings: int) -> dict:
    sample = msgspec.msgpack.encode(_joint_states(1))
    out = {"payload_bytes": len(sample)}
    for kind in ("typed", "raw"):
        out[kind] = {"throughput": _throughput(kind, count), "latency": _latency(kind, pings)}
    return out


def _throughput(kind: str, count: int) -> dict:
    pub_session, sub_session = _sessions()
    received = [0]
    done = threading.Event()
    raw_payload = msgspec.msgpack.encode(_joint_states(1))
    try:
        if kind == "typed":
            pub_bus, sub_bus = Bus(pub_session), Bus(sub_session)

            def on_message(_m: JointStates) -> None:
                received[0] += 1
                if received[0] == count:
                    done.set()

            sub_bus.subscribe("bench/joint_states", JointStates, on_message)
            time.sleep(0.5)
            publisher = pub_bus.publisher("bench/joint_states")
            messages = [_joint_states(i) for i in range(count)]
            start = time.perf_counter()
            for message in messages:
                publisher.put(message)
        else:
            def on_sample(_s) -> None:
                received[0] += 1
                if received[0] == count:
                    done.set()

            subscriber = sub_session.declare_subscriber("bench/raw", on_sample)
            time.sleep(0.5)
            publisher = pub_session.declare_publisher("bench/raw", congestion_control=zenoh.CongestionControl.BLOCK)
            start = time.perf_counter()
            for _ in range(count):
                publisher.put(raw_payload)
        done.wait(60)
        elapsed = time.perf_counter() - start
        if kind == "raw":
            subscriber.undeclare()
    finally:
        pub_session.close()
        sub_session.close()
    return {"messages": count, "received": received[0], "lost": count - received[0],
            "messages_per_s": received[0] / elapsed}


def _latency(kind: str, pings: int) -> dict:
    """Round trips through an echo on a second session; one-way = round trip / 2."""
    a, b = _sessions()
    replies: queue.SimpleQueue = queue.SimpleQueue()
    raw_payload = msgspec.msgpack.encode(_joint_states(1))
    try:
        if kind == "typed":
            bus_a, bus_b = Bus(a), Bus(b)
            echo = bus_b.publisher("bench/pong")
            bus_b.subscribe("bench/ping", JointStates, echo.put)
            bus_a.subscribe("bench/pong", JointStates, replies.put)
            ping = bus_a.publisher("bench/ping")
            send = lambda i: ping.put(_joint_states(i))  # noqa: E731
        else:
            echo_pub = b.declare_publisher("bench/rawpong", congestion_control=zenoh.CongestionControl.BLOCK)
            b.declare_subscriber("bench/rawping", lambda s: echo_pub.put(s.payload.to_bytes()))
            a.declare_subscriber("bench/rawpong", lambda s: replies.put(s.payload.to_bytes()))
            ping_pub = a.declare_publisher("bench/rawping", congestion_control=zenoh.CongestionControl.BLOCK)
            send = lambda _i: ping_pub.put(raw_payload)  # noqa: E731
        time.sleep(0.5)
        for i in range(50):  # warm up
            send(i)
            replies.get(timeout=5)
        samples = []
        for i in range(pings):
            start = time.perf_counter()
            send(i)
            replies.get(timeout=5)
            samples.append((time.perf_counter() - start) / 2 * 1e6)
    finally:
        a.close()
        b.close()
    samples.sort()
    return {"p50_us": samples[len(samples) // 2], "p99_us": samples[int(len(samples) * 0.99)],
            "mean_us": statistics.fmean(samples)}


# -- 3: odometry accuracy ----------------------------------------------------------------------


def odometry_accuracy(laps: int) -> dict:
    """One joint-state stream of an N-lap mission of a robot whose true geometry is not
    the nominal one, integrated the seed's way and ours (see bare_loop.py)."""
    return bare_loop("accuracy", f"--laps={laps}")


# -- printing ----------------------------------------------------------------------------------


def print_messaging(m: dict) -> None:
    print(f"\nmessaging ({m['payload_bytes']}-byte joint-state message, two sessions over loopback TCP)")
    print(f"{'':<8}{'msg/s':>12}{'lost':>7}{'p50 us':>9}{'p99 us':>9}")
    for kind in ("typed", "raw"):
        t, lat = m[kind]["throughput"], m[kind]["latency"]
        print(f"{kind:<8}{t['messages_per_s']:>12.0f}{t['lost']:>7}{lat['p50_us']:>9.1f}{lat['p99_us']:>9.1f}")
    throughput_ratio = m["typed"]["throughput"]["messages_per_s"] / m["raw"]["throughput"]["messages_per_s"]
    print(f"typed/raw throughput {throughput_ratio:.2f}x, "
          f"latency p50 {m['typed']['latency']['p50_us'] / m['raw']['latency']['p50_us']:.2f}x")


def print_overhead(results: dict) -> None:
    print("\nmesh overhead (lockstep, all services) against the bare in-process loop")
    print(f"{'laps':>5}{'Hz':>6}{'sim s':>9}{'mesh s':>9}{'bare s':>9}{'ratio':>8}{'mesh s/sim s':>14}")
    for row in results["laps"] + [r for r in results["rates"] if r["control_hz"] != 60]:
        print(f"{row['laps']:>5}{row['control_hz']:>6}{row['sim_time_s']:>9.1f}{row['mesh_wall_s']:>9.1f}"
              f"{row['bare_wall_s']:>9.2f}{row['ratio']:>8.1f}{row['mesh_wall_per_sim_s']:>14.4f}")


def print_growth(g: dict) -> None:
    laps, rates = g["wall_s_per_lap"], g["wall_per_sim_s_per_hz"]
    print(f"\ncost growth: {laps['slope']:.2f} s of wall time per lap (R^2 {laps['r2']:.4f}); "
          f"{rates['slope'] * 1000:.3f} ms of wall per sim second per Hz of control rate (R^2 {rates['r2']:.4f})")


def print_odometry(o: dict) -> None:
    t = o["true_robot"]
    print(f"\nodometry on one {o['laps']}-lap joint-state stream ({o['path_m']:.1f} m) of a robot with true "
          f"r_L {t['radius_left']}, r_R {t['radius_right']}, b {t['separation']} m")
    for name, row in o["methods"].items():
        print(f"  {name:<44} end error {row['end_error_m']:.4f} m, heading {row['heading_error_rad']:.4f} rad, "
              f"{row['error_per_m'] * 1000:.3f} mm per m")
    print(f"  ratio (seed / wheelmesh end error): {o['ratio']:.1f}x")
