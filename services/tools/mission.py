"""`wheelmesh mission boxes --laps N`: the seed's Part 4, ten laps around the boxes, as a
client of a running mesh; prints Table 3 and writes `summary.json`
(the procedure: services/tools/boxes_mission.py)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from services.tools.boxes_mission import (
    BoxesMission,
    add_mission_arguments,
    check_mission_arguments,
    incomplete_mission,
    print_report,
)
from services.tools.fleet_mission import FleetMission, print_fleet_report
from shared.contract.keys import Keys, robot_names
from shared.contract.summary import write_summary
from shared.mesh.bus import RequestError
from shared.mesh.node import ConfigError, ServiceContext, add_service_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    parser.add_argument("course", choices=("boxes",), help="boxes: the seed's rectangle around the boxes")
    add_mission_arguments(parser)
    parser.add_argument("--robots", default=None, metavar="N|A,B,...",
                        help="drive every robot of a fleet (as `wheelmesh sim --robots`), each from its own corner")
    parser.add_argument("--run-dir", type=Path, default=Path("."), help="where summary.json is written")
    parser.add_argument("--ready-timeout", type=float, default=60.0,
                        help="wall seconds to wait for the services to answer")


def run(args: argparse.Namespace) -> int:
    check_mission_arguments(args)
    try:
        fleet = [Keys(name) for name in robot_names(args.robots, args.robot)]
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    with ServiceContext(args, "mission") as ctx:
        try:
            mission = FleetMission(ctx.bus, fleet) if len(fleet) > 1 else BoxesMission(ctx.bus, ctx.keys)
            summary = mission.run(args.laps, timeout=args.timeout, ready_timeout=args.ready_timeout)
        except (TimeoutError, RequestError, RuntimeError) as exc:
            print(f"wheelmesh mission: error: {exc}", file=sys.stderr)
            return 1
    if summary is None:
        return 130
    path = write_summary(summary, args.run_dir)
    (print_fleet_report if len(fleet) > 1 else print_report)(summary)
    if (error := incomplete_mission(summary, path)) is not None:
        print(f"wheelmesh mission: error: {error}", file=sys.stderr)
        return 1
    return 0
