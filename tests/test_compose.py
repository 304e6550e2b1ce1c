"""docker-compose.yml, checked against the CLI and run without Docker.

Docker does not run on our machines, so the compose topology runs here as processes:
the router and every service in client mode against it, the one-shot mission included,
with each command taken from docker-compose.yml (the endpoint and paths pointed at
this test's port and directory, and one lap instead of ten).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from services.cli import build_parser
from shared.mesh.supervision import ServiceProcess

from conftest import REPO, free_port, wait_for

COMPOSE = yaml.safe_load((REPO / "docker-compose.yml").read_text())
SERVICES = COMPOSE["services"]


@pytest.mark.parametrize("name", sorted(SERVICES))
def test_every_compose_command_is_a_valid_wheelmesh_command(name):
    command = SERVICES[name]["command"]
    args = build_parser(command[0]).parse_args(command)  # exits (fails the test) on a bad flag
    assert args.command == command[0]


def test_compose_has_a_router_every_service_and_a_one_shot_mission():
    assert {"router", "sim", "odometry", "controller", "markers", "recorder", "mission"} <= SERVICES.keys()
    assert SERVICES["mission"]["restart"] == "no"
    for name, service in SERVICES.items():
        assert service.get("init") is True, name
        if name != "router":
            assert service["command"][service["command"].index("--zenoh-mode"):][:2] == ["--zenoh-mode", "client"]
            assert "./runs:/app/runs" in service["volumes"]


def localised(command: list[str], endpoint: str, run_dir: Path) -> list[str]:
    out = []
    for arg in command:
        arg = arg.replace("tcp/router:7447", endpoint).replace("tcp/0.0.0.0:7447", endpoint)
        arg = arg.replace("runs/compose", str(run_dir))
        out.append(arg)
    if out[0] == "mission":
        out[out.index("--laps") + 1] = "1"
    return out


@pytest.mark.integration
def test_the_compose_topology_runs_one_lap_without_docker(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_dir = tmp_path / "compose"
    processes = {}
    try:
        for name in ("router", "sim", "odometry", "controller", "markers", "recorder"):
            argv = localised(SERVICES[name]["command"], endpoint, run_dir)
            processes[name] = ServiceProcess(name, argv, tmp_path / f"{name}.log")
        mission = subprocess.run(
            [sys.executable, "-m", "services.cli", *localised(SERVICES["mission"]["command"], endpoint, run_dir)],
            cwd=REPO, capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL,
        )
        assert mission.returncode == 0, mission.stderr[-3000:]
        summary = json.loads((run_dir / "summary.json").read_text())
        assert summary["markers"] == 4 and len(summary["laps"]) == 1
        assert all(p.alive() for p in processes.values())
    finally:
        statuses = {name: p.stop(signal.SIGINT, timeout=20) for name, p in reversed(processes.items())}
    assert statuses == dict.fromkeys(statuses, 0), {n: processes[n].output[-2000:] for n in statuses}
    wait_for(lambda: (run_dir / "mission.rrd").exists(), timeout=5)
    verify = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(run_dir / "mission.rrd")],
                            capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr
