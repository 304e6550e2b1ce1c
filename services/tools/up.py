"""`wheelmesh up`: every service as its own OS process, supervised, in one run directory.

SIGINT/SIGTERM are forwarded; if one service dies `up` says which and stops the rest;
stragglers are killed (services/tools/supervision.py).
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from services.tools.supervision import ServiceMesh, add_mesh_arguments, add_share_arguments, mesh_options
from shared.mesh.session import Interrupted


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_mesh_arguments(parser)
    add_share_arguments(parser)


def run(args: argparse.Namespace) -> int:
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    mesh = ServiceMesh(mesh_options(args), stop=stop)
    mesh.start()
    status = 0
    try:
        mesh.wait_ready()
        print(f"wheelmesh up: {', '.join(mesh.services)} running; run directory {mesh.options.run_dir}",
              flush=True)
        mesh.watch()
        stop.wait()
        if mesh.died is not None:
            raise mesh.died
    except Interrupted:
        pass
    except RuntimeError as exc:  # ServiceDied among them: the service's own words
        print(f"wheelmesh up: error: {exc}; stopping the rest", file=sys.stderr, flush=True)
        status = 1
    finally:
        mesh.stop()
    return status
