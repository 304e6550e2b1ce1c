"""`wheelmesh router`: a Zenoh router in a zenoh-python session, for multi-machine meshes.

Services then run in client mode against it (`--zenoh-mode client --connect
tcp/<router>:7447`), as docker-compose.yml does.
"""

from __future__ import annotations

import argparse

from shared.mesh.service import ServiceContext, add_service_arguments


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_service_arguments(parser)
    parser.set_defaults(mode="router")


def run(args: argparse.Namespace) -> int:
    with ServiceContext(args, "router", hub=True) as ctx:
        ctx.log.info("routing; listening on %s", args.listen or "the default endpoint")
        ctx.stop.wait()
    return 0
