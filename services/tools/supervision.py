"""Service processes, supervised: one `wheelmesh <command>` each, in one run directory.

`ServiceProcess` is one service in its own process group, logging to a file, stopped
with SIGINT (or SIGTERM) and killed if it will not go. `ServiceMesh` starts every service
of one robot (what `wheelmesh up`, `demo` and `bench` run): the simulator listens on the
mesh endpoint (default `tcp/127.0.0.1:7447`, the same as a service started by hand, so
any Zenoh tool can join), the others connect to it in peer mode. Each logs to
`<run dir>/<service>.log`. A service that dies while the mesh runs is started again with
the same command (`MeshOptions.restarts` times at most, after a growing pause, logged),
unless it stopped on a configuration error (exit status 2: it would fail again) or has
used up its restarts; then the mesh says which service died and why, and stops the rest.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

from shared.contract.course import DEFAULT_WORLD, WORLDS, start_poses
from shared.contract.keys import DEFAULT_ROBOT, Keys, robot_names
from shared.contract.messages import ServiceStats, SimInfo
from shared.contract.params import ParamsError, load_params
from shared.core.goal_executor import MODES, OPEN_LOOP
from shared.mesh.bus import Bus, RequestError
from shared.mesh.node import ConfigError, ServiceFailed
from shared.mesh.placement import Placement, place_process
from shared.mesh.session import (
    DEFAULT_ENDPOINT,
    DEFAULT_SECURE_ENDPOINT,
    ZenohConfigError,
    build_config,
    free_port,
    open_session,
)
from shared.mesh.supervisor_watch import SUPERVISOR_PID_ENV

log = logging.getLogger("wheelmesh.supervision")
REPO = Path(__file__).resolve().parents[2]
PASSIVE_ROLES = ("markers", "recorder", "record")  # they follow; nobody waits for them: niced when placed
STOP_ORDER = ("controller", "odometry", "markers", "recorder", "record", "sim", "router")
READY_TIMEOUT_S = 60.0
WATCH_PERIOD_S = 0.2  # wall s between looks at the service processes
RESTART_PAUSE_S = (0.2, 1.0, 2.0, 5.0)  # wall s before the 1st, 2nd, 3rd, later restart of a service
DEFAULT_RESTARTS = 3
CONFIG_ERROR_STATUS = 2  # what a service exits with on a bad flag or file: a restart would fail again
# What a service prints when it fails: argparse's "error:", logging's "ERROR", a traceback's
# last line ("SomethingError: ...", "...Exception: ...").
ERROR_LINE = re.compile(r"error|exception", re.IGNORECASE)
SPAWN_VIEWER = "spawn"  # --viewer without a URL: start one
VIEWER_PORT = 9876  # Rerun's own default: a viewer already listening there is used as it is
VIEWER_START_TIMEOUT_S = 30.0
VIEWER_URL = re.compile(r"rerun(\+https?)?://[^/\s]+/proxy")


WHEELMESH = (sys.executable, "-m", "services.cli")  # how a built-in service starts


@dataclass(frozen=True)
class Replacement:
    """`--replace NAME=COMMAND`: the user's program in the place of built-in service NAME,
    run from `cwd` with the flags the built-in would get (all but its command name)."""

    program: tuple[str, ...]
    cwd: Path


class ServiceProcess:
    """One service subprocess (`wheelmesh <command>`, or a replacement's program with the
    same flags) in its own process group, logging to a file."""

    def __init__(self, name: str, argv: list[str], log_path: Path, replacement: Replacement | None = None):
        self.name = name
        self.argv = argv
        self.log_path = log_path
        self.replacement = replacement
        self.placement: tuple[frozenset[int], bool] | None = None  # (its cores, niced), when placed
        log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = log_path.open("ab")
        command = [*WHEELMESH, *argv] if replacement is None else [*replacement.program, *argv[1:]]
        # A wheelmesh service starts with SIGINT and SIGTERM held (a child inherits the mask):
        # a stop while its interpreter starts waits for services/cli.py to take it, not
        # Python's default (killed by the signal, or a traceback from inside an import). A
        # replacement's program starts as a user would start it.
        held = {signal.SIGINT, signal.SIGTERM} if replacement is None else set()
        previous = signal.pthread_sigmask(signal.SIG_BLOCK, held)
        try:
            # A new session: terminal signals reach only the supervisor, which forwards them.
            self.proc = subprocess.Popen(
                command, stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                start_new_session=True, cwd=REPO if replacement is None else replacement.cwd,
                env={**os.environ, SUPERVISOR_PID_ENV: str(os.getpid())},  # it stops if we are killed
            )
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, previous)

    @property
    def output(self) -> str:
        return self.log_path.read_text(errors="replace")

    def last_error(self) -> str:
        """The service's own last word on what went wrong: its last line that reports an
        error (a one-line flag error, a logged ERROR, a traceback's exception), else its
        last line."""
        lines = [line.strip() for line in self.output.splitlines() if line.strip()]
        for line in reversed(lines):
            if ERROR_LINE.search(line):
                return line
        return lines[-1] if lines else "(no output)"

    def alive(self) -> bool:
        return self.proc.poll() is None

    def send_signal(self, sig: int) -> None:
        if self.alive():
            with contextlib.suppress(ProcessLookupError):  # it exited just now
                os.killpg(self.proc.pid, sig)

    def wait(self, timeout: float) -> int | None:
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def stop(self, sig: int | None = signal.SIGINT, timeout: float = 15.0) -> int:
        """Signal (unless `sig` is None: already signalled), wait, kill if it will not go;
        the exit status."""
        if sig is not None:
            self.send_signal(sig)
        if self.wait(timeout) is None:
            log.warning("%s did not stop within %g s: killing it", self.name, timeout)
            self.send_signal(signal.SIGKILL)
            self.proc.wait()
        self._log.close()
        return self.proc.returncode


SESSION_CLOSE_TIMEOUT_S = 5.0  # wall s the supervisor waits for its own session to close when it stops
OPTIONAL_SERVICES = ("odometry", "controller", "markers", "record", "recorder")


@dataclass
class MeshOptions:
    robot: str = DEFAULT_ROBOT
    robots: list[str] = field(default_factory=list)  # several robots in one world (empty: `robot` alone)
    world: str = DEFAULT_WORLD
    endpoint: str = DEFAULT_ENDPOINT
    run_dir: Path = Path("runs")
    params: str | None = None
    control_mode: str = OPEN_LOOP
    control_period: int | None = None  # closed loop: ticks per control period (None: the controller's default)
    lockstep: bool = True
    realtime_factor: float = 0.0
    record: bool = True
    gui: bool = False
    log_level: str | None = None
    sim_args: list[str] = field(default_factory=list)
    restarts: int = 0  # times each service is started again after it died (0: a death stops the mesh)
    viewer: str | None = None  # a Rerun viewer's URL the recorder streams to, SPAWN_VIEWER: start one
    secure: str | None = None  # the secrets directory of a secure mesh (shared/mesh/session.py)
    ros2: bool = False  # the ROS 2 bridge too (`wheelmesh ros2`, the ros2 extra)
    rosbag2: bool = False  # a rosbag2 bag beside the MCAP recording
    without: list[str] = field(default_factory=list)  # services of the mesh not started (e.g. controller)
    only: list[str] = field(default_factory=list)  # this host's share of the mesh (empty: every service)
    hub_elsewhere: bool = False  # the sim runs on another host, at `endpoint`: it is not started here
    local_router: bool = False  # a router on this host, linked to the hub; this host's services its clients
    replace: dict[str, Replacement] = field(default_factory=dict)  # service -> the program run in its place
    # The sim's stepping thread on a core of its own (shared/mesh/placement.py); the default
    # as `--placement`'s: $WHEELMESH_PLACEMENT, else off.
    placement: bool = field(default_factory=lambda: os.environ.get("WHEELMESH_PLACEMENT", "off") == "auto")


def add_mesh_arguments(parser: argparse.ArgumentParser, *, realtime_default: float = 1.0) -> None:
    parser.add_argument("--robot", default=DEFAULT_ROBOT, help="robot name, the key prefix wheelmesh/<robot>/")
    parser.add_argument("--robots", default=None, metavar="N|A,B,...",
                        help="several robots in one world: a count (<robot>1 ... <robot>N) or names; an odometry, "
                             "a controller, a marker recorder and an MCAP recorder per robot, one Rerun recorder")
    parser.add_argument("--world", choices=sorted(WORLDS), default=DEFAULT_WORLD,
                        help="the sim's world: boxes (the seed's course, room for 4 robots) or open (a floor, a lane "
                             "per robot)")
    parser.add_argument("--endpoint", default=None,
                        help=f"where the simulator listens and the others connect (default {DEFAULT_ENDPOINT}; "
                             f"with --secure {DEFAULT_SECURE_ENDPOINT})")
    parser.add_argument("--secure", metavar="DIR", default=None,
                        help="a secure mesh: mutual TLS with each service's own certificate from DIR and the sim's "
                             "access rules (create DIR with `wheelmesh secure init DIR`)")
    parser.add_argument("--run-dir", type=Path, default=None,
                        help="where logs, markers, recording and summary go (default runs/<timestamp>/)")
    parser.add_argument("--params", metavar="FILE.toml|PRESET", default=None,
                        help="believed geometry and gains for odometry and controller (e.g. calibration.toml)")
    parser.add_argument("--mode", dest="control_mode", choices=MODES, default=OPEN_LOOP, help="controller mode")
    parser.add_argument("--control-period", type=int, default=None, metavar="TICKS",
                        help="closed loop: ticks per control period, also its latency (the controller's flag)")
    parser.add_argument("--pacing", choices=("lockstep", "realtime"), default="lockstep",
                        help="lockstep: time steps only as far as the controller (and a mission setting up) "
                             "has promised, deterministic; realtime: the sim keeps its own pace")
    parser.add_argument("--realtime-factor", type=float, default=realtime_default,
                        help=f"sim seconds per wall second, an upper bound in lockstep; 0 = as fast as possible "
                             f"(default {realtime_default:g})")
    parser.add_argument("--no-record", action="store_true",
                        help="do not start the recorders (Rerun: mission.rrd, MCAP: mission.mcap)")
    parser.add_argument("--viewer", nargs="?", const=SPAWN_VIEWER, default=None, metavar="URL",
                        help="also stream the recording, as it is written, to a Rerun viewer: without URL, open one "
                             f"(it stays open after the run; one already on port {VIEWER_PORT} is used); with URL, "
                             f"a running one, e.g. rerun+http://127.0.0.1:{VIEWER_PORT}/proxy")
    parser.add_argument("--gui", action="store_true", help="open PyBullet's window")
    parser.add_argument("--log-level", default=None, help="for every service (default INFO)")
    parser.add_argument("--restarts", type=int, default=DEFAULT_RESTARTS, metavar="N",
                        help=f"start a service that died again, up to N times (default {DEFAULT_RESTARTS}; "
                             "0: a death stops everything)")
    parser.add_argument("--ros2", action="store_true",
                        help="also start the ROS 2 bridge (`wheelmesh ros2`; needs `uv sync --extra ros2`)")
    parser.add_argument("--rosbag2", action="store_true",
                        help="also record a rosbag2 bag of the ROS topics beside mission.mcap (mission_rosbag2/)")
    parser.add_argument("--without", action="append", default=[], choices=OPTIONAL_SERVICES, metavar="SERVICE",
                        help=f"do not start this service, repeatable ({', '.join(OPTIONAL_SERVICES)}): e.g. the "
                             "controller, to drive from ROS 2 or to run one of your own")
    parser.add_argument("--placement", choices=("auto", "off"), default=os.environ.get("WHEELMESH_PLACEMENT", "off"),
                        help="auto: on two cores or more, the sim steps on the last core alone and every other "
                             "service runs on the rest, the recorders and the markers niced; off: where the OS puts "
                             "them (default: $WHEELMESH_PLACEMENT or off; docs/results.md says why)")
    parser.add_argument("--replace", action="append", default=[], metavar="SERVICE=COMMAND",
                        help="run COMMAND in the place of a built-in service, repeatable, with the flags it would get "
                             "(docs/nodes.md lists them), supervised and restarted like it: e.g. "
                             "controller='python examples/proportional_controller.py'")
    parser.add_argument("--sim-arg", action="append", default=[], metavar="ARG",
                        help="extra argument for `wheelmesh sim`, repeatable (e.g. --sim-arg=--true-separation=0.33)")


def mesh_options(args: argparse.Namespace) -> MeshOptions:
    if args.params is not None:
        try:
            load_params(args.params)  # refuse a bad file before anything starts
        except ParamsError as exc:
            raise ConfigError(str(exc)) from exc
    try:
        robots = robot_names(args.robots, args.robot)
        start_poses(args.world, len(robots))  # room for them all
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    if args.realtime_factor < 0:
        raise ConfigError("--realtime-factor must be >= 0")
    if not 0 <= args.restarts <= 100:
        raise ConfigError("--restarts must be between 0 and 100")
    if args.rosbag2 and args.no_record:
        raise ConfigError("--rosbag2 is a recording: it cannot go with --no-record")
    if args.viewer is not None and args.no_record:
        raise ConfigError("--viewer shows what the recorder sends: it cannot go with --no-record")
    if args.viewer not in (None, SPAWN_VIEWER) and not VIEWER_URL.fullmatch(args.viewer):
        raise ConfigError(f"--viewer {args.viewer!r}: expected a URL like rerun+http://127.0.0.1:{VIEWER_PORT}/proxy")
    endpoint = args.endpoint or (DEFAULT_SECURE_ENDPOINT if args.secure else DEFAULT_ENDPOINT)
    if args.secure is not None:
        try:  # a missing or incomplete DIR, a plain endpoint: one line now, not one per service
            build_config(connect=[endpoint], secure=args.secure, role="mission")
        except ZenohConfigError as exc:
            raise ConfigError(str(exc)) from exc
    replace = replacements(args.replace, without=args.without)
    only, hub_elsewhere, local_router = host_share(args)
    if hub_elsewhere:
        endpoint = args.connect
    return MeshOptions(
        robot=robots[0], robots=robots if len(robots) > 1 else [], world=args.world, endpoint=endpoint,
        run_dir=args.run_dir or new_run_dir(), secure=args.secure,
        params=args.params, control_mode=args.control_mode, control_period=args.control_period,
        lockstep=args.pacing == "lockstep",
        realtime_factor=args.realtime_factor, record=not args.no_record, gui=args.gui,
        log_level=args.log_level, sim_args=list(args.sim_arg), restarts=args.restarts, viewer=args.viewer,
        ros2=args.ros2 or "ros2" in only, rosbag2=args.rosbag2, without=list(args.without), replace=replace,
        placement=args.placement == "auto", only=only, hub_elsewhere=hub_elsewhere, local_router=local_router,
    )


SHARE_SERVICES = ("sim", *OPTIONAL_SERVICES, "ros2")


def add_share_arguments(parser: argparse.ArgumentParser) -> None:
    """`up`'s flags for one host's share of a mesh that spans several (docs/deploy.md)."""
    parser.add_argument("--only", default=None, metavar="SERVICE,...",
                        help=f"start only these services on this host ({', '.join(SHARE_SERVICES)}), e.g. "
                             "--only sim --endpoint tcp/<this host>:7447 on one host and --only odometry,controller "
                             "--connect tcp/<that host>:7447 on another")
    parser.add_argument("--connect", default=None, metavar="ENDPOINT",
                        help="the hub (the sim) runs on another host, at ENDPOINT: the services here join it and "
                             "no sim is started here")
    parser.add_argument("--router", action="store_true",
                        help="with --connect: a Zenoh router on this host linked to the hub, and the services here "
                             "its clients (one link per host across the network)")


def host_share(args: argparse.Namespace) -> tuple[list[str], bool, bool]:
    """`--only`, `--connect` and `--router`, checked: (services, hub elsewhere, local router)."""
    only_flag, connect, router = getattr(args, "only", None), getattr(args, "connect", None), getattr(args, "router",
                                                                                                       False)
    only = [name.strip() for name in only_flag.split(",")] if only_flag is not None else []
    unknown = [name for name in only if name not in SHARE_SERVICES]
    if unknown or (only_flag is not None and not only):
        raise ConfigError(f"--only {only_flag!r}: services are {', '.join(SHARE_SERVICES)}")
    if only and args.without:
        raise ConfigError("--only and --without: give one or the other")
    if connect is not None:
        if args.endpoint is not None:
            raise ConfigError("--connect (a hub on another host) and --endpoint (the hub here): give one")
        if "sim" in only:
            raise ConfigError("--only sim with --connect: the sim is the hub; start it with --endpoint "
                              "tcp/<this host's address>:7447")
        if args.secure is not None:
            try:
                build_config(connect=[connect], secure=args.secure, role="mission")
            except ZenohConfigError as exc:
                raise ConfigError(str(exc)) from exc
        elif not connect.startswith("tcp/"):
            raise ConfigError(f"--connect {connect!r}: expected tcp/<host>:<port> (tls/ with --secure)")
    elif router:
        raise ConfigError("--router links this host to a hub on another: it needs --connect")
    return only, connect is not None, router


REPLACEABLE_SERVICES = ("sim", *OPTIONAL_SERVICES, "ros2")


def replacements(flags: list[str], *, without: list[str]) -> dict[str, Replacement]:
    """`--replace SERVICE=COMMAND` flags, checked: a known service, once, not also
    `--without`, a program that exists. `python` is this environment's interpreter."""
    replace: dict[str, Replacement] = {}
    for flag in flags:
        name, equals, command = flag.partition("=")
        if not equals or name not in REPLACEABLE_SERVICES:
            raise ConfigError(f"--replace {flag!r}: expected SERVICE=COMMAND with SERVICE one of "
                              f"{', '.join(REPLACEABLE_SERVICES)}")
        if name in replace or name in without:
            raise ConfigError(f"--replace {name}: {'given twice' if name in replace else 'and --without ' + name}")
        try:
            program = shlex.split(command)
        except ValueError as exc:
            raise ConfigError(f"--replace {name}: cannot read the command {command!r}: {exc}") from exc
        if not program:
            raise ConfigError(f"--replace {name}: the command is empty")
        if program[0] in ("python", "python3"):
            program[0] = sys.executable  # the environment wheelmesh runs in, with shared.* importable
        elif shutil.which(program[0]) is None:
            raise ConfigError(f"--replace {name}: no program {program[0]!r}")
        script = next((Path(arg) for arg in program[1:2] if arg.endswith(".py")), None)
        if script is not None and not script.is_file():
            raise ConfigError(f"--replace {name}: no file {script}")
        replace[name] = Replacement(tuple(program), Path.cwd())
    return replace


def viewer_url(viewer: str) -> str:
    return f"rerun+http://127.0.0.1:{VIEWER_PORT}/proxy" if viewer == SPAWN_VIEWER else viewer


def spawn_viewer(timeout: float = VIEWER_START_TIMEOUT_S) -> None:
    """Open the Rerun viewer on VIEWER_PORT, unless one listens there already; returns once
    it accepts connections. It runs in a session of its own with its output discarded, so
    it stays open after the run and holds none of our pipes."""
    if _listening(VIEWER_PORT):
        return
    viewer = subprocess.Popen([sys.executable, "-m", "rerun", "--port", str(VIEWER_PORT)], stdin=subprocess.DEVNULL,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + timeout
    while not _listening(VIEWER_PORT):
        if viewer.poll() is not None:
            raise ConfigError(f"--viewer: the Rerun viewer exited with status {viewer.returncode} before it listened "
                              f"on port {VIEWER_PORT} (no display? then use --viewer URL for one elsewhere)")
        if time.monotonic() > deadline:
            raise ConfigError(f"--viewer: the Rerun viewer did not listen on port {VIEWER_PORT} within {timeout:g} s")
        time.sleep(0.1)
    log.info("Rerun viewer started (pid %d) on port %d", viewer.pid, VIEWER_PORT)


def _listening(port: int) -> bool:
    with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=0.5):
        return True
    return False


def new_run_dir(root: Path = Path("runs")) -> Path:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    candidate, n = root / stamp, 1
    while candidate.exists():
        n += 1
        candidate = root / f"{stamp}-{n}"
    return candidate


class ServiceMesh:
    """Start, watch and stop the services of one robot, or of every robot of a fleet."""

    def __init__(self, options: MeshOptions, *, stop: threading.Event | None = None):
        """`stop`: the supervisor's own stop event; its bus's waits end when it is set."""
        self.options = options
        self.stop_event = stop or threading.Event()
        self.fleet = [Keys(name) for name in options.robots or [options.robot]]
        self.keys = self.fleet[0]
        self.services: dict[str, ServiceProcess] = {}
        self.roles: dict[str, tuple[Keys, str]] = {}  # service -> (the robot it answers for, its role)
        self.bus: Bus | None = None
        self.died: ServiceDied | None = None  # the first service that exited under `watch`
        self.restarted: dict[str, int] = {}  # service -> times started again
        scheme = "tls" if options.secure else "tcp"
        self.local_endpoint = f"{scheme}/127.0.0.1:{free_port()}" if options.local_router else ""
        self._lock = threading.Lock()

    def _starts_here(self, service: str) -> bool:
        o = self.options
        if service == "sim" and o.hub_elsewhere:
            return False
        return service in o.only if o.only else service not in o.without

    @property
    def joined_endpoint(self) -> str:
        """What this host's services connect to: the hub, or this host's router linked to it."""
        return self.local_endpoint if self.options.local_router else self.options.endpoint

    def _common(self, robot: str) -> list[str]:
        common = ["--robot", robot, *(["--secure", self.options.secure] if self.options.secure else [])]
        if self.options.log_level:
            common += ["--log-level", self.options.log_level]
        return common

    def service_commands(self, placement: Placement | None = None) -> dict[str, list[str]]:
        """Service name -> its command line. A fleet's per-robot services are named (and
        write files named) with their robot: `odometry.a`, `markers.a.jsonl`."""
        o = self.options
        connect = ["--connect", self.joined_endpoint, *(["--zenoh-mode", "client"] if o.local_router else [])]
        params = ["--params", o.params] if o.params else []
        pacing = (["--lockstep"] if o.lockstep else []) + ["--realtime-factor", str(o.realtime_factor)]
        fleet = len(self.fleet) > 1
        robots = ["--robots", ",".join(keys.robot for keys in self.fleet)] if fleet else []
        commands: dict[str, tuple[Keys, list[str]]] = {
            "sim": (self.keys, ["sim", "--listen", o.endpoint, *pacing, *(["--gui"] if o.gui else []), *robots,
                                "--world", o.world,
                                *([] if placement is None else ["--pin-core", str(placement.sim_core)]), *o.sim_args]),
        }
        for keys, start in zip(self.fleet, start_poses(o.world, len(self.fleet)), strict=True):
            tag = f".{keys.robot}" if fleet else ""
            # Each odometry starts where its robot does (the sim places it there).
            initial = [f"--initial-pose={start.x!r},{start.y!r},{start.theta!r}"] if fleet else []

            def file(stem: str, suffix: str, tag=tag) -> str:
                return str(o.run_dir / f"{stem}{tag}{suffix}")

            commands[f"odometry{tag}"] = (keys, ["odometry", *connect, *params, *initial,
                                                 "--checkpoint", file("odometry", ".checkpoint")])
            commands[f"controller{tag}"] = (keys, ["controller", *connect, *params, "--mode", o.control_mode, *(
                [] if o.control_period is None else ["--control-period", str(o.control_period)])])
            commands[f"markers{tag}"] = (keys, ["markers", *connect, "--file", file("markers", ".jsonl")])
            if o.record:
                commands[f"record{tag}"] = (keys, ["record", *connect, "--output", file("mission", ".mcap")])
            if o.rosbag2:
                commands[f"rosbag2{tag}"] = (keys, ["record", *connect, "--format", "rosbag2", "--output",
                                                    file("mission_rosbag2", "")])
            if o.ros2:
                namespace = [f"--ros-namespace=/{keys.robot}"] if fleet else []
                # ROS drives when no wheelmesh controller runs: in lockstep, then, so does the bridge.
                ros_lockstep = ["--lockstep"] if o.lockstep and "controller" in o.without else []
                commands[f"ros2{tag}"] = (keys, ["ros2", *connect, *namespace, *ros_lockstep])
        if o.record:
            viewer = [] if o.viewer is None else ["--connect-viewer", viewer_url(o.viewer)]
            commands["recorder"] = (self.keys, ["recorder", *connect, *robots, "--save", str(o.run_dir / "mission.rrd"),
                                                *viewer])
        commands = {name: command for name, command in commands.items() if self._starts_here(name.split(".")[0])}
        if o.local_router:
            commands = {"router": (self.keys, ["router", "--listen", self.local_endpoint, "--connect", o.endpoint]),
                        **commands}
        self.roles = {name: (keys, argv[0]) for name, (keys, argv) in commands.items()}
        return {name: [argv[0], *self._common(keys.robot), *argv[1:]] for name, (keys, argv) in commands.items()}

    def start(self) -> None:
        self.options.run_dir.mkdir(parents=True, exist_ok=True)
        if self.options.viewer == SPAWN_VIEWER:
            spawn_viewer()
        placement = Placement.for_this_machine() if self.options.placement else None
        if placement is not None:
            log.info("placement: the sim steps on core %d alone, everything else on %s", placement.sim_core,
                     sorted(placement.other_cores))
        for name, argv in self.service_commands(placement).items():
            role = self.roles[name][1]
            self.services[name] = ServiceProcess(name, argv, self.options.run_dir / f"{name}.log",
                                                 self.options.replace.get(name.split(".")[0]))
            if placement is not None and role != "sim":  # the sim places its own threads (--pin-core)
                self.services[name].placement = (placement.other_cores, role in PASSIVE_ROLES)
                place_process(self.services[name].proc.pid, placement.other_cores, passive=role in PASSIVE_ROLES)
        log.info("started %s; logs in %s", ", ".join(f"{name} pid {service.proc.pid}"
                                                     for name, service in self.services.items()),
                 self.options.run_dir)
        # Our own session only after every child is spawned: never fork with a session open.
        config = build_config(connect=[self.joined_endpoint], secure=self.options.secure, role="mission",
                              mode="client" if self.options.local_router else None)
        self.bus = Bus(open_session(config, stop=self.stop_event), stop=self.stop_event)

    def wait_ready(self, timeout: float = READY_TIMEOUT_S) -> SimInfo:
        """Until every service answers over Zenoh; the simulator's world description."""
        deadline = time.monotonic() + timeout
        info: SimInfo | None = None
        # The hub on another host first: this host's share is ready once it answers too.
        waited = [("sim", "sim")] if self.options.hub_elsewhere else []
        waited += [(name, self.roles[name][1]) for name, service in self.services.items()
                   # A program of the user's need not answer `<service>/stats` (what uses it waits
                   # for it), and a router answers nothing: its clients' answers come through it.
                   if self.roles[name][1] != "router" and (service.replacement is None or self.roles[name][1] == "sim")]
        for index, (name, role) in enumerate(waited):
            keys = self.roles[name][0] if name in self.roles else self.keys
            # The sim answers for every robot of its world; the others for their own.
            asks = [(k.sim_info, SimInfo) for k in self.fleet] if role == "sim" else [(keys.stats(role), ServiceStats)]
            for key, reply_type in asks:
                try:
                    reply = self.bus.request_when_answering(key, None, reply_type, alive=self.check_alive,
                                                            timeout=max(deadline - time.monotonic(), 0.0))
                except RequestError as exc:
                    waiting = ", ".join(n if n in self.services else f"the sim at {self.options.endpoint}"
                                        for n, _role in waited[index:])
                    raise RuntimeError(f"not ready within {timeout:g} s: {waiting} ({exc})") from exc
                if role == "sim" and info is None:
                    info = reply
        return info

    def watch(self) -> None:
        """From now on, a service that exits sets `died` and the stop event, so whatever
        waits on the mesh's bus gives up at once."""

        def watchdog() -> None:
            while not self.stop_event.wait(WATCH_PERIOD_S):
                for name, service in list(self.services.items()):
                    if not service.alive() and not self._restart(name, service):
                        self.died = ServiceDied(service)
                        self.stop_event.set()
                        return

        threading.Thread(target=watchdog, name="watchdog", daemon=True).start()

    def _restart(self, name: str, service: ServiceProcess) -> bool:
        """Start a dead service again if its policy allows; False if it does not."""
        count = self.restarted.get(name, 0)
        status = service.proc.returncode
        if status == CONFIG_ERROR_STATUS or count >= self.options.restarts:
            return False
        pause = RESTART_PAUSE_S[min(count, len(RESTART_PAUSE_S) - 1)]
        log.warning("service %s exited with status %s (%s); starting it again in %g s (restart %d of %d)",
                    name, status, service.last_error(), pause, count + 1, self.options.restarts)
        if self.stop_event.wait(pause):
            return True  # stopping anyway
        with self._lock:  # never start one after stop() has signalled the others
            if self.stop_event.is_set():
                return True
            service.stop(None, timeout=0)  # reaped; closes its log
            self.restarted[name] = count + 1
            self.services[name] = ServiceProcess(name, service.argv, service.log_path, service.replacement)
            if service.placement is not None:  # where the one before ran
                self.services[name].placement = service.placement
                place_process(self.services[name].proc.pid, service.placement[0], passive=service.placement[1])
        return True

    def cpu_seconds(self) -> dict[str, float]:
        """CPU time (user + system) each running service has used so far, from /proc."""
        tick = os.sysconf("SC_CLK_TCK")
        used = {}
        for name, service in self.services.items():
            try:
                fields = Path(f"/proc/{service.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            used[name] = (int(fields[11]) + int(fields[12])) / tick  # utime, stime
        return used

    def check_alive(self) -> None:
        for service in self.services.values():
            if not service.alive():
                raise ServiceDied(service)

    def stop(self) -> dict[str, int]:
        """Stop in an order that lets each finish its work (the sim last); exit statuses."""
        with self._lock:
            self.stop_event.set()  # the watchdog ends: these exits are ours
        statuses = {}
        names = sorted(self.services, key=lambda name: STOP_ORDER.index(self.roles[name][1])
                       if self.roles[name][1] in STOP_ORDER else len(STOP_ORDER))
        for name in names:
            self.services[name].send_signal(signal.SIGINT)
        # Our own session closes beside them, bounded: a fresh-clone run's `up` did not
        # signal any service within 30 s of its SIGINT, its session's close the only step
        # before (the mesh was busy: a recorder catching up on 24,000 rows).
        if self.bus is not None:
            closing = threading.Thread(target=self.bus.close, name="close-session", daemon=True)
            closing.start()
            closing.join(SESSION_CLOSE_TIMEOUT_S)
            if closing.is_alive():
                log.warning("our Zenoh session did not close within %g s: left to the exit", SESSION_CLOSE_TIMEOUT_S)
            self.bus = None
        for name in names:
            statuses[name] = self.services[name].stop(None)
        bad = {n: s for n, s in statuses.items() if s != 0}
        if bad:
            log.warning("exit statuses: %s", bad)
        return statuses


class ServiceDied(ServiceFailed):
    """A service exited while it should run; the message carries its own last error."""

    def __init__(self, service: ServiceProcess):
        super().__init__(f"service {service.name} exited with status {service.proc.returncode}: "
                         f"{service.last_error()} (log: {service.log_path})")
        self.name = service.name
