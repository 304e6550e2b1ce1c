"""`wheelmesh mission boxes --laps N`: the seed's Part 4, ten laps around the boxes, as a
client of a running mesh; prints Table 3 and writes `summary.json`
(the procedure: services/tools/boxes_mission.py)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from services.tools.boxes_mission import BoxesMission, add_mission_arguments, check_mission_arguments, print_report
from shared.contract.summary import write_summary
from shared.mesh.bus import RequestError
from shared.mesh.service import ServiceContext, add_service_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    parser.add_argument("course", choices=("boxes",), help="boxes: the seed's rectangle around the boxes")
    add_mission_arguments(parser)
    parser.add_argument("--run-dir", type=Path, default=Path("."), help="where summary.json is written")
    parser.add_argument("--ready-timeout", type=float, default=60.0,
                        help="wall seconds to wait for the services to answer")


def run(args: argparse.Namespace) -> int:
    check_mission_arguments(args)
    with ServiceContext(args, "mission") as ctx:
        try:
            summary = BoxesMission(ctx.bus, ctx.keys).run(
                args.laps, timeout=args.timeout, ready_timeout=args.ready_timeout)
        except (TimeoutError, RequestError, RuntimeError) as exc:
            print(f"wheelmesh mission: error: {exc}", file=sys.stderr)
            return 1
    if summary is None:
        return 130
    write_summary(summary, args.run_dir)
    print_report(summary)
    return 0
