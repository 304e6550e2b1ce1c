"""What a read flood costs the clock: one closed-loop lap on a fresh mesh, alone and with a
reader in another process asking `sim/history` for 6000 rows in a loop on several threads
(a viewer gone wrong), alternated, side by side in one run. The sim answers reads on a
thread of its own within a share of a core (shared/mesh/read_queries.py).

    python -m services.tools.bench.reads --flood tcp/127.0.0.1:7447 --readers 4

is the flooding reader on its own: plain zenoh-python, no wheelmesh code, as the audit's."""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgspec

from services.tools.bench.meshes import CLOSED_LOOP_PERIOD, run_on_a_mesh
from services.tools.boxes_mission import BoxesMission
from services.tools.supervision import REPO, MeshOptions
from shared.contract.keys import DEFAULT_ROBOT
from shared.core.goal_executor import CLOSED_LOOP
from shared.mesh.session import free_port

READERS = 4
ROUNDS = 3


class ReadFlood(msgspec.Struct):
    readers: int
    laps: int
    plain_s: list[float]  # each round's lap, unflooded
    flooded_s: list[float]  # and flooded
    replies: list[int]  # the replies the flooding reader got in each flooded round
    ratio: float  # median flooded / median plain


def measure(rounds: int = ROUNDS, readers: int = READERS, laps: int = 1) -> ReadFlood:
    plain, flooded, replies = [], [], []
    for _ in range(rounds):
        for flood in (False, True):
            wall, count = _lap(laps, readers if flood else 0)
            (flooded if flood else plain).append(wall)
            if flood:
                replies.append(count)
            print(f"  {'flooded' if flood else 'plain':<8}{wall:6.2f} s" + (f"  ({count} replies)" if flood else ""),
                  flush=True)
    return ReadFlood(readers=readers, laps=laps, plain_s=plain, flooded_s=flooded, replies=replies,
                     ratio=statistics.median(flooded) / statistics.median(plain))


def _lap(laps: int, readers: int) -> tuple[float, int]:
    options = MeshOptions(endpoint=f"tcp/127.0.0.1:{free_port()}", realtime_factor=0.0, control_mode=CLOSED_LOOP,
                          run_dir=Path(tempfile.mkdtemp(prefix="wheelmesh-bench-")), record=False,
                          control_period=CLOSED_LOOP_PERIOD)

    def drive(mesh) -> tuple[float, int]:
        flooder = None
        if readers:
            flooder = subprocess.Popen([sys.executable, "-m", "services.tools.bench.reads", "--flood", options.endpoint,
                                        "--readers", str(readers)], cwd=REPO, stdout=subprocess.PIPE,
                                       stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL, text=True)
            flooder.stdout.readline()  # its session is open
        try:
            started = time.monotonic()
            BoxesMission(mesh.bus, mesh.keys, progress=lambda _line: None).run(laps)
            return time.monotonic() - started, _stop(flooder)
        finally:
            if flooder is not None and flooder.poll() is None:
                flooder.kill()

    result, _cpu, _ = run_on_a_mesh(options, drive)
    return result


def _stop(flooder: subprocess.Popen | None) -> int:
    """The replies a flooding reader got, once it stopped (0 for none)."""
    if flooder is None:
        return 0
    flooder.terminate()
    out, _ = flooder.communicate(timeout=20)
    lines = out.strip().splitlines()
    return int(lines[-1]) if lines and lines[-1].isdigit() else 0


def print_reads(r: ReadFlood) -> None:
    print(f"\nread flood: one closed-loop lap alone and with {r.readers} threads asking sim/history for 6000 rows "
          f"in a loop (median of {len(r.plain_s)})")
    print(f"  plain {statistics.median(r.plain_s):.2f} s, flooded {statistics.median(r.flooded_s):.2f} s: "
          f"{r.ratio:.2f}x ({', '.join(map(str, r.replies))} replies)")


def _flood(endpoint: str, readers: int) -> None:
    """Ask for the oldest 6000 rows in a loop on `readers` threads until SIGTERM; print the
    replies got."""
    import signal

    import zenoh

    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", msgspec.json.encode([endpoint]).decode())
    session = zenoh.open(config)
    request = msgspec.msgpack.encode({"after_stamp_ns": -1, "max_rows": 6000})
    key = f"wheelmesh/{DEFAULT_ROBOT}/sim/history"
    replies, stop = [0], threading.Event()

    def ask() -> None:
        while not stop.is_set():
            for reply in session.get(key, payload=request, timeout=10):
                replies[0] += reply.ok is not None

    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    for _ in range(readers):
        threading.Thread(target=ask, daemon=True).start()
    print("open", flush=True)
    stop.wait()
    print(replies[0], flush=True)
    # The asking threads are inside Zenoh's get: the interpreter's end would tear them down
    # there and abort the process ("FATAL: exception not rethrown"). Nothing is left to do.
    os._exit(0)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flood", metavar="ENDPOINT", required=True)
    parser.add_argument("--readers", type=int, default=READERS)
    arguments = parser.parse_args()
    _flood(arguments.flood, arguments.readers)
