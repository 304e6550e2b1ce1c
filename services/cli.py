"""`wheelmesh <command>`: one console script for every service and client.

Each command lives in its own module exposing `add_arguments(parser)` and
`run(args) -> exit status`; only the chosen command's module is imported, so
`wheelmesh odometry` never loads PyBullet.
"""

from __future__ import annotations

import os
import signal
import sys

if __name__ == "__main__" or os.path.basename(sys.argv[0]) == "wheelmesh":
    # Held from the first line: a SIGINT or SIGTERM while the modules below load (zenoh,
    # cryptography: a service started by `up` and stopped at once) raised a KeyboardInterrupt
    # traceback from inside an import; held, it arrives once `_main` is ready for it.
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    # A process started in the background by a shell inherits SIGINT ignored, and Python
    # then leaves it so: an early SIGINT (the supervisor's way to stop a service) was lost
    # and the service ran on. It always means stop here.
    signal.signal(signal.SIGINT, signal.default_int_handler)

import argparse  # noqa: E402
import errno  # noqa: E402
import faulthandler  # noqa: E402
import importlib  # noqa: E402
import logging  # noqa: E402

import zenoh  # noqa: E402

from shared.contract.params import ParamsError  # noqa: E402
from shared.mesh.node import ConfigError, ServiceFailed, setup_logging  # noqa: E402
from shared.mesh.session import Interrupted, ZenohConfigError  # noqa: E402

COMMANDS: dict[str, tuple[str, str]] = {
    # mesh nodes
    "sim": ("services.nodes.sim.command", "the PyBullet simulator: wheel commands in; clock, joints, truth out"),
    "odometry": ("services.nodes.odometry", "odometry estimator: joint states in; odom and odom->base_link out"),
    "controller": ("services.nodes.controller",
                   "wheel controller: goals in; wheel commands out (open or closed loop)"),
    "markers": ("services.nodes.markers", "markers service: the seed's mark_position, every marker kept"),
    "recorder": ("services.nodes.recorder.service",
                 "Rerun recorder: everything under the robot's prefix into a .rrd file"),
    "record": ("services.nodes.mcap_recorder",
               "recorder of every stream of the robot into an .mcap file, or a rosbag2 bag (--format rosbag2)"),
    "ros2": ("services.nodes.ros2_bridge.service",
             "the ROS 2 bridge: ROS topics and services in and out (needs `uv sync --extra ros2`)"),
    # tools
    "replay": ("services.tools.replay", "publish a recorded .mcap's streams again, in sim time, under any robot"),
    "contract": ("services.tools.contract", "the wire contract as data: every key, its owner, JSON Schemas, lockstep"),
    "router": ("services.tools.router", "a Zenoh router, for services in client mode (docker compose)"),
    "secure": ("services.tools.secure", "secure init DIR: a certificate authority, role certificates, access rules"),
    "up": ("services.tools.up", "start every service as its own process and supervise them"),
    "mission": ("services.tools.mission", "client: drive the seed's laps around the boxes, print Table 3"),
    "calibrate": ("services.tools.calibrate",
                  "estimate wheel radii and separation by driving: seed, least squares, UMBmark"),
    "bench": ("services.tools.bench", "benchmarks: mesh overhead, messaging, odometry accuracy, cost growth"),
    "demo": ("services.tools.demo", "the main job: up + mission boxes --laps 10 + clean shutdown"),
}


def build_parser(command: str | None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="wheelmesh",
        description="A differential-drive robot stack as a mesh of processes over Eclipse Zenoh.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, summary) in COMMANDS.items():
        command_parser = sub.add_parser(name, help=summary, description=summary)
        if name == command:
            importlib.import_module(module).add_arguments(command_parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    # SIGTERM unwinds like Ctrl-C (finally blocks stop what a command started); services
    # and supervisors replace both with a stop event of their own. Set first: a signal
    # while the command's modules load (a service restarted and stopped at once) is a
    # quiet exit too, not a traceback.
    signal.signal(signal.SIGTERM, _raise_keyboard_interrupt)
    # `kill -USR1 <pid>`: every thread's Python stack into the log, for a process that hangs.
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    try:
        return _main(sys.argv[1:] if argv is None else argv)
    except KeyboardInterrupt:
        return 130


def _main(argv: list[str]) -> int:
    command = next((arg for arg in argv if not arg.startswith("-")), None)
    # The command's modules load with SIGINT and SIGTERM held back: a signal inside a C
    # extension's import (numpy's, pybullet's) surfaces as an ImportError traceback, not
    # as the interrupt; held, it arrives once the import is done and stops us quietly.
    held = {signal.SIGINT, signal.SIGTERM}
    signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        parser = build_parser(command if command in COMMANDS else None)
    finally:
        stopped = _release(held)
    if stopped:  # a stop that came while the modules loaded: nothing was started, a clean exit
        return 0
    args = parser.parse_args(argv)
    setup_logging(getattr(args, "log_level", None))
    # Zenoh's own log (Rust side): errors only unless RUST_LOG asks for more.
    zenoh.init_log_from_env_or("error")
    run = importlib.import_module(COMMANDS[args.command][0]).run
    try:
        return run(args)
    except (ConfigError, ParamsError, ZenohConfigError) as exc:
        parser.exit(2, f"wheelmesh {args.command}: error: {exc}\n")
    except ServiceFailed as exc:  # a tool's service failed: its own words, not a traceback
        print(f"wheelmesh {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except Interrupted as exc:  # asked to stop before it was up: a clean stop
        logging.getLogger(f"wheelmesh.{args.command}").info("%s", exc)
        if exc.thread_in_zenoh:
            # A thread still inside zenoh.open (a client waiting for its router) would be
            # torn down as the interpreter ends, and abort the process (SIGABRT, "FATAL:
            # exception not rethrown"). Nothing is started yet: end here, output flushed.
            logging.shutdown()
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(0)
        return 0
    except OSError as exc:
        if exc.errno not in (errno.ENOSPC, errno.EDQUOT):
            raise
        # A full disk under something the command writes last (a summary, a picture).
        print(f"wheelmesh {args.command}: error: disk full: cannot write {exc.filename or 'a file'} "
              f"({exc.strerror})", file=sys.stderr)
        return 1


def _release(held: set[signal.Signals]) -> bool:
    """Unblock `held`; True if one of them was waiting. Asked of the kernel before the
    unblock, whatever the signal's disposition (an ignored one is dropped at the unblock)."""
    if held & signal.sigpending():
        return True
    try:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, held)
    except KeyboardInterrupt:  # one came between the two calls
        return True
    return False


def _raise_keyboard_interrupt(_signum: int, _frame: object) -> None:
    raise KeyboardInterrupt


if __name__ == "__main__":
    sys.exit(main())
