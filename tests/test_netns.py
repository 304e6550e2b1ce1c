"""The mesh across a real link: the simulator in one network namespace, every other
service and the mission in another, a veth pair between them (as root). The link is
taken down for 5 s mid-lap and brought back: the services reconnect, the mission
completes, the odometry fetches the rows it missed."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from conftest import REPO, wait_for

pytestmark = pytest.mark.integration

HUB_ADDRESS, SERVICES_ADDRESS = "10.77.0.1", "10.77.0.2"
DOWN_S = 5.0


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


@dataclass
class Namespaces:
    hub: str
    services: str
    veth: str  # the services' end of the pair

    def start(self, namespace: str, argv: list[str], log: Path) -> subprocess.Popen:
        return subprocess.Popen(["ip", "netns", "exec", namespace, sys.executable, "-m", "services.cli", *argv],
                                cwd=REPO, stdout=log.open("wb"), stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, start_new_session=True)


@pytest.fixture
def namespaces() -> Iterator[Namespaces]:
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root")
    tag = f"wm{os.getpid() % 100000}"
    ns = Namespaces(hub=f"{tag}hub", services=f"{tag}svc", veth=f"{tag}s")
    try:
        ip("netns", "add", ns.hub)
        ip("netns", "add", ns.services)
        ip("link", "add", f"{tag}h", "netns", ns.hub, "type", "veth", "peer", "name", ns.veth, "netns", ns.services)
        for namespace, device, address in ((ns.hub, f"{tag}h", HUB_ADDRESS), (ns.services, ns.veth, SERVICES_ADDRESS)):
            ip("-n", namespace, "addr", "add", f"{address}/24", "dev", device)
            ip("-n", namespace, "link", "set", device, "up")
            ip("-n", namespace, "link", "set", "lo", "up")
        yield ns
    finally:
        for namespace in (ns.hub, ns.services):
            subprocess.run(["ip", "netns", "del", namespace], capture_output=True)


def test_a_link_down_for_5_s_mid_lap_is_survived(namespaces: Namespaces, tmp_path: Path):
    hub = f"tcp/{HUB_ADDRESS}:7447"
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    connect = ["--connect", hub]
    processes = {
        "sim": namespaces.start(namespaces.hub, ["sim", "--listen", hub, "--lockstep", "--realtime-factor", "0"],
                                run_dir / "sim.log"),
    }
    for name, argv in {
        "odometry": ["odometry", *connect, "--checkpoint", str(run_dir / "odometry.checkpoint")],
        "controller": ["controller", *connect, "--mode", "closed-loop"],
        "markers": ["markers", *connect, "--file", str(run_dir / "markers.jsonl")],
    }.items():
        processes[name] = namespaces.start(namespaces.services, argv, run_dir / f"{name}.log")
    mission = None
    try:
        mission = namespaces.start(namespaces.services, ["mission", "boxes", "--laps", "1", *connect,
                                                         "--run-dir", str(run_dir)], run_dir / "mission.log")
        markers = run_dir / "markers.jsonl"
        wait_for(lambda: markers.exists() and len(markers.read_text().splitlines()) >= 2, timeout=90,
                 what="the first drive's marker")
        ip("-n", namespaces.services, "link", "set", namespaces.veth, "down")
        time.sleep(DOWN_S)
        ip("-n", namespaces.services, "link", "set", namespaces.veth, "up")
        assert mission.wait(timeout=180) == 0, (run_dir / "mission.log").read_text()[-3000:]
    finally:
        for process in [mission, *processes.values()]:
            if process is not None and process.poll() is None:
                os.killpg(process.pid, 2)
        for process in [mission, *processes.values()]:
            if process is not None:
                process.wait(timeout=30)
    summary = json.loads((run_dir / "summary.json").read_text())
    labels = [json.loads(line)["label"] for line in (run_dir / "markers.jsonl").read_text().splitlines()]
    assert sorted(label for label in labels if label.startswith("lap")) == [f"lap 1 leg {i}" for i in range(1, 5)]
    assert summary["closure"]["true_distance_from_start_m"] < 0.01
    assert summary["closure"]["odom_error_m"] < 0.01
    sim_log = (run_dir / "sim.log").read_text()
    assert "lockstep participant left: controller" in sim_log and "did not answer" not in sim_log
    print(f"link down {DOWN_S:g} s mid-lap: closure {summary['closure']['true_distance_from_start_m']:.4f} m, "
          f"odometry {summary['closure']['odom_error_m']:.4f} m from the truth")
