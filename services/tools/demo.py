"""`wheelmesh demo`: the main job. `up` + `mission boxes --laps 10` + a clean shutdown.

Starts every service in lockstep (as fast as the mesh allows, deterministic), runs the
seed's ten laps around the boxes, prints Table 3 and the per-lap figures, writes
`summary.json` beside the logs, markers and recording in `runs/<timestamp>/`, stops
every service and exits 0.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

import msgspec

from services.tools.boxes_mission import (
    BoxesMission,
    add_mission_arguments,
    check_mission_arguments,
    incomplete_mission,
    print_report,
)
from services.tools.calibration import calibrate
from services.tools.fleet_mission import FleetMission, print_fleet_report
from services.tools.supervision import ServiceMesh, add_mesh_arguments, mesh_options
from shared.contract.summary import write_summary
from shared.mesh.session import Interrupted

log = logging.getLogger("wheelmesh.demo")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_mesh_arguments(parser, realtime_default=0.0)  # minutes, not the seed's 21
    add_mission_arguments(parser)
    parser.add_argument("--calibrate", action="store_true",
                        help="run `wheelmesh calibrate` on this robot first and use its calibration.toml")


def run(args: argparse.Namespace) -> int:
    check_mission_arguments(args)
    options = mesh_options(args)
    if args.calibrate:
        path = options.run_dir / "calibration.toml"
        calibrate(path, sim_args=options.sim_args, log_dir=options.run_dir, secure=options.secure)
        options.params = str(path)
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    mesh = ServiceMesh(options, stop=stop)
    mesh.start()
    status = 1
    try:
        info = mesh.wait_ready()
        print(f"wheelmesh demo: {', '.join(mesh.services)} up ({info.pacing}); "
              f"{args.laps} laps, {options.control_mode}; run directory {options.run_dir}", flush=True)
        mesh.watch()
        fleet = len(mesh.fleet) > 1
        if fleet:
            summary = FleetMission(mesh.bus, mesh.fleet).run(args.laps, timeout=args.timeout)
        else:
            summary = BoxesMission(mesh.bus, mesh.keys).run(args.laps, timeout=args.timeout)
        if mesh.died is not None:
            raise mesh.died
        if summary is None:
            status = 130
        else:
            params = options.params or "nominal"
            if fleet:
                summary.robots = {name: msgspec.structs.replace(robot, params=params)
                                  for name, robot in summary.robots.items()}
            else:
                summary = msgspec.structs.replace(summary, params=params)
            path = write_summary(summary, options.run_dir)
            (print_fleet_report if fleet else print_report)(summary)
            files = "markers.<robot>.jsonl, mission.rrd, mission.<robot>.mcap" if fleet else \
                "markers.jsonl, mission.rrd, mission.mcap"
            print(f"\nwrote {path}; logs, {files if options.record else files.split(',')[0]} in {options.run_dir}")
            if (error := incomplete_mission(summary, path)) is not None:
                raise RuntimeError(error)
            status = 0
    except Interrupted:
        status = 130
    except (RuntimeError, TimeoutError) as exc:  # ServiceDied among them: the service's own words
        print(f"wheelmesh demo: error: {exc}", file=sys.stderr, flush=True)
    finally:
        stop.set()
        statuses = mesh.stop()
    failed = {name: code for name, code in statuses.items() if code != 0}
    if failed and status == 0:
        log.error("services did not stop cleanly: %s", failed)
        status = 1
    return status
