"""`wheelmesh up`: every service as its own OS process, supervised, in one run directory.

SIGINT/SIGTERM are forwarded; if one service dies `up` says which and stops the rest;
stragglers are killed (shared/mesh/supervision.py).
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading

from shared.mesh.supervision import ServiceDied, ServiceMesh, add_mesh_arguments, mesh_options

log = logging.getLogger("wheelmesh.up")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_mesh_arguments(parser)


def run(args: argparse.Namespace) -> int:
    mesh = ServiceMesh(mesh_options(args))
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    mesh.start()
    status = 0
    try:
        mesh.wait_ready()
        print(f"wheelmesh up: {', '.join(mesh.services)} running; run directory {mesh.options.run_dir}",
              flush=True)
        while not stop.wait(0.5):
            mesh.check_alive()
    except (ServiceDied, RuntimeError) as exc:
        log.error("%s; stopping the rest", exc)
        status = 1
    finally:
        mesh.stop()
    return status
