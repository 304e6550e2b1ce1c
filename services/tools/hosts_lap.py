"""A mission across emulated hosts, each service started with the flags a user types.

The sim on host "a" (`wheelmesh sim --listen tcp/<a>:7447`), the odometry, the controller
and the mission on "b", the markers and both recorders on "c", each of them given only
`--connect tcp/<a>:7447` (or `--secure DIR` and `tls/`). `during(hosts, run_dir)` runs
while the mission drives (a cut, a change of delay); then every service is stopped with
SIGINT and must exit 0. Used by tests/test_hosts.py and `wheelmesh bench --only hosts`.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from services.tools.emulated_hosts import EmulatedHosts

HOSTS = ("a", "b", "c")
PLACEMENT = {"sim": "a", "odometry": "b", "controller": "b", "mission": "b", "markers": "c", "recorder": "c",
             "record": "c"}
PORT = 7447


def final_poses(summary: dict) -> dict:
    """The poses a run's summary.json gives at its start and end, true and estimated (not
    the end's stamp: when the mission saw the last goal done depends on the timing)."""
    return {(moment, frame): summary[moment][frame] for moment in ("initial", "final") for frame in ("true", "odom")}


@dataclass
class HostLap:
    status: int | None  # the mission's exit status; None if it did not end in time
    wall_s: float
    run_dir: Path  # the mission's (summary.json), and where each service's log and output is found
    service_status: dict[str, int | None] = field(default_factory=dict)
    outputs: dict[str, Path] = field(default_factory=dict)  # "markers", "rrd", "mcap" -> file

    @property
    def summary(self) -> dict:
        return json.loads((self.run_dir / "summary.json").read_text())

    def log(self, name: str) -> str:
        found = sorted(self.run_dir.rglob(f"{name}.log"))
        return found[0].read_text(errors="replace") if found else ""

    def markers(self) -> list[dict]:
        path = self.outputs["markers"]
        return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []

    def failure(self) -> str:
        """What a failed lap's logs end with, for an assertion's message."""
        return "\n".join(f"--- {path.relative_to(self.run_dir)}\n{path.read_text(errors='replace')[-1500:]}"
                         for path in sorted(self.run_dir.rglob("*.log")))


def lap_across_hosts(hosts: EmulatedHosts, run_dir: Path, *, mode: str = "closed-loop", laps: int = 1,
                     secure: Path | None = None, client: bool = False, by_up: bool = False, router: bool = False,
                     during: Callable[[EmulatedHosts, Path], None] | None = None,
                     after: Callable[[EmulatedHosts], None] | None = None, recorder_args: tuple[str, ...] = (),
                     timeout: float = 240.0) -> HostLap:
    """One mission across `hosts` (placed as PLACEMENT); see the module docstring.
    `client` starts every service but the sim as a client of the sim's router; `by_up`
    starts each host's share with `wheelmesh up --only ...` (`router`: with a router of
    its own on b and c) instead of one command per service. `after(hosts)` runs once the
    mission has ended, before the services stop (a viewer's look at the recorder's last
    state); `recorder_args` go to the Rerun recorder (e.g. `--serve`)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    scheme = "tls" if secure else "tcp"
    hub = f"{scheme}/{hosts.address(PLACEMENT['sim'])}:{PORT}"
    mesh = ["--secure", str(secure)] if secure else []
    joined = [*mesh, "--connect", hub, *(["--zenoh-mode", "client"] if client else [])]
    if by_up:
        processes = _start_shares(hosts, run_dir, hub, mesh, mode, router)
        outputs = {"markers": run_dir / "c" / "markers.jsonl", "rrd": run_dir / "c" / "mission.rrd",
                   "mcap": run_dir / "c" / "mission.mcap"}
    else:
        processes = _start_services(hosts, run_dir, hub, mesh, joined, mode, recorder_args)
        outputs = {"markers": run_dir / "markers.jsonl", "rrd": run_dir / "mission.rrd",
                   "mcap": run_dir / "mission.mcap"}
    mission = None
    started = time.monotonic()
    status: int | None = None
    try:
        mission = hosts.start(PLACEMENT["mission"], ["mission", "boxes", "--laps", str(laps), *joined,
                                                     "--run-dir", str(run_dir)], run_dir / "mission.log")
        if during is not None:
            during(hosts, outputs["markers"])
        try:
            status = mission.wait(timeout=max(1.0, timeout - (time.monotonic() - started)))
        except subprocess.TimeoutExpired:
            status = None
        wall_s = time.monotonic() - started
        if after is not None:
            after(hosts)
    finally:
        service_status = _stop([mission, *processes.values()], list(processes))
    return HostLap(status=status, wall_s=wall_s, run_dir=run_dir, service_status=service_status, outputs=outputs)


def _start_services(hosts: EmulatedHosts, run_dir: Path, hub: str, mesh: list[str], joined: list[str],
                    mode: str, recorder_args: tuple[str, ...]) -> dict[str, subprocess.Popen]:
    argv = {
        "sim": ["sim", *mesh, "--listen", hub, "--lockstep", "--realtime-factor", "0"],
        "odometry": ["odometry", *joined, "--checkpoint", str(run_dir / "odometry.checkpoint")],
        "controller": ["controller", *joined, "--mode", mode],
        "markers": ["markers", *joined, "--file", str(run_dir / "markers.jsonl")],
        "recorder": ["recorder", *joined, "--save", str(run_dir / "mission.rrd"), "--no-png", *recorder_args],
        "record": ["record", *joined, "--output", str(run_dir / "mission.mcap")],
    }
    return {name: hosts.start(PLACEMENT[name], command, run_dir / f"{name}.log") for name, command in argv.items()}


def _start_shares(hosts: EmulatedHosts, run_dir: Path, hub: str, mesh: list[str], mode: str,
                  router: bool) -> dict[str, subprocess.Popen]:
    """`wheelmesh up --only <this host's services>` on each host, in lockstep as fast as it goes."""
    common = [*mesh, "--realtime-factor", "0", "--mode", mode, "--restarts", "0"]
    shares = {}
    for host in HOSTS:
        services = [name for name, placed in PLACEMENT.items() if placed == host and name != "mission"]
        where = ["--endpoint", hub] if "sim" in services else ["--connect", hub, *(["--router"] if router else [])]
        shares[f"up.{host}"] = hosts.start(host, ["up", "--only", ",".join(services), *where, *common,
                                                  "--run-dir", str(run_dir / host)], run_dir / f"up.{host}.log")
    return shares


def wait_for_markers(path: Path, count: int, timeout: float = 120.0) -> None:
    """Until `count` markers are in the run's markers.jsonl (a point mid-lap to cut at)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and len(path.read_text().splitlines()) >= count:
            return
        time.sleep(0.05)
    raise TimeoutError(f"{count} markers not written within {timeout:g} s")


def _stop(processes: list[subprocess.Popen | None], names: list[str]) -> dict[str, int | None]:
    """SIGINT to each still running, then their exit statuses (None: killed after 30 s)."""
    for process in processes:
        if process is not None and process.poll() is None:
            os.killpg(process.pid, signal.SIGINT)
    statuses = {}
    for name, process in zip(["mission", *names], processes, strict=True):
        if process is None:
            continue
        try:
            statuses[name] = process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
            statuses[name] = None
    statuses.pop("mission", None)
    return statuses
