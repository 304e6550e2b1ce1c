"""docker-compose.yml, checked against the CLI and run for real under a Docker engine of
the test's own (tests/docker_engine.py): the README's compose commands, one lap."""

from __future__ import annotations

import json
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml
from docker_engine import docker_engine

from services.cli import build_parser
from services.tools.emulated_hosts import EmulatedHosts, unavailable_reason

from conftest import REPO, free_port, wait_for

# One worker runs both compose laps, one after the other, on one engine's images.
pytestmark = pytest.mark.xdist_group("compose")

COMPOSE = yaml.safe_load((REPO / "docker-compose.yml").read_text())
SERVICES = COMPOSE["services"]
VARIABLE = re.compile(r"\$\{(\w+):-([^}]*)\}")  # ${NAME:-default}, as compose interpolates it


def interpolated(command: list[str], environment: dict[str, str] | None = None) -> list[str]:
    environment = environment or {}
    return [VARIABLE.sub(lambda m: environment.get(m.group(1), m.group(2)), arg) for arg in command]


WHEELMESH_SERVICES = sorted(name for name, service in SERVICES.items() if "entrypoint" not in service)


@pytest.mark.parametrize("name", WHEELMESH_SERVICES)
def test_every_compose_command_is_a_valid_wheelmesh_command(name):
    command = interpolated(SERVICES[name]["command"])
    args = build_parser(command[0]).parse_args(command)  # exits (fails the test) on a bad flag
    assert args.command == command[0]


def test_compose_has_a_router_every_service_and_a_one_shot_mission_of_settable_laps():
    assert {"router", "sim", "odometry", "controller", "markers", "recorder", "mission", "ros2"} == SERVICES.keys()
    assert SERVICES["ros2"]["profiles"] == ["ros2"]  # only with --profile ros2
    assert SERVICES["mission"]["restart"] == "no"
    for name, service in SERVICES.items():
        assert service.get("init") is True, name
    for name in WHEELMESH_SERVICES:  # secure by default, unprivileged
        service, command = SERVICES[name], SERVICES[name]["command"]
        assert command[command.index("--secure"):][:2] == ["--secure", "/secrets"], name
        assert "./runs:/app/runs" in service["volumes"]
        if name != "router":
            assert service["user"] == "1000:1000"
            assert command[command.index("--zenoh-mode"):][:2] == ["--zenoh-mode", "client"]
            hub = "tls/127.0.0.1:7447" if service.get("network_mode") == "host" else "tls/router:7447"
            assert interpolated(command)[command.index("--connect"):][:2] == ["--connect", hub]
            assert service["depends_on"]["router"] == {"condition": "service_healthy"}
            # Its own certificate and key and the CA's certificate, read-only: never another's, never ca.key.
            role = command[0]
            assert sorted(v for v in service["volumes"] if "secrets" in v) == sorted(
                f"./secrets/{file}:/secrets/{file}:ro" for file in ("ca.pem", f"{role}.pem", f"{role}.key"))
    router = SERVICES["router"]["command"]
    assert {"--make-secrets", "--run-as"} <= set(router) and router[router.index("--run-as") + 1] == "1000:1000"
    assert interpolated(SERVICES["router"]["ports"]) == ["127.0.0.1:7447:7447"]  # the host's loopback only
    # A share per host (docs/deploy.md): the router reached by the host's address, which its secrets name ...
    across = {"WHEELMESH_HOST": "10.0.1.2"}
    assert interpolated(SERVICES["router"]["ports"], across) == ["10.0.1.2:7447:7447"]
    assert interpolated(router, across)[router.index("--host") + 1] == "10.0.1.2"
    # ... and the clients pointed at a router elsewhere (the ROS bridge, on the host's network,
    # reaches this host's router as published)
    for name in set(WHEELMESH_SERVICES) - {"router"}:
        command, elsewhere = SERVICES[name]["command"], {"WHEELMESH_HUB": "tls/10.0.1.2:7447", **across}
        assert interpolated(command, elsewhere)[command.index("--connect") + 1] == "tls/10.0.1.2:7447", name
    mission = SERVICES["mission"]["command"]
    assert interpolated(mission)[mission.index("--laps") + 1] == "10"
    assert interpolated(mission, {"WHEELMESH_LAPS": "3"})[mission.index("--laps") + 1] == "3"


def compose_command(engine) -> list[str]:
    """`docker compose` (v2) where the client has it, else `docker-compose` (v1)."""
    return ["docker", "compose"] if engine.run("docker", "compose", "version").returncode == 0 else ["docker-compose"]


def copy_of_the_repository(project: Path) -> Path:
    """What a clone holds (tracked and new files), as a user's checkout on a host."""
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO, capture_output=True,
                           text=True, check=True).stdout.split()
    for name in files:
        if (REPO / name).is_file():
            (project / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / name, project / name)
    return project


@pytest.fixture(scope="module")
def docker_root(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """One engine's data for the module's tests, so that the image is built once."""
    root = tmp_path_factory.mktemp("docker")
    yield root
    shutil.rmtree(root / "data", ignore_errors=True)


def exit_codes(engine, compose: list[str], project: Path) -> dict[str, str]:
    ids = engine.run(*compose, "ps", "-q", cwd=project).stdout.split()
    states = engine.run("docker", "inspect", "--format", "{{.Name}} {{.State.ExitCode}}", *ids).stdout
    return dict(line.split() for line in states.splitlines())


def assert_one_lap_recorded(run_dir: Path) -> dict:
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["markers"] == 4 and len(summary["laps"]) == 1
    assert summary["closure"]["odom_error_m"] < 0.002
    labels = [json.loads(line)["label"] for line in (run_dir / "markers.jsonl").read_text().splitlines()]
    assert labels == ["mission start", *(f"lap 1 leg {leg}" for leg in range(1, 5)), "mission end"]
    verify = subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(run_dir / "mission.rrd")],
                            capture_output=True, text=True, timeout=120)
    assert verify.returncode == 0, verify.stderr
    return summary


@pytest.mark.integration
def test_docker_compose_up_runs_one_lap_and_everything_stops_cleanly(tmp_path_factory, docker_root: Path):
    project = copy_of_the_repository(tmp_path_factory.mktemp("compose") / "wheelmesh")
    figures = {}
    with docker_engine(docker_root, keep_data=True) as engine:
        start = time.monotonic()
        figures["base image"] = engine.ensure_image(project / "Dockerfile")
        figures["base image s"] = time.monotonic() - start
        compose = compose_command(engine)
        try:
            assert not (project / "secrets").exists()  # a fresh clone: nothing before `up`
            start = time.monotonic()
            # A free host port: a mesh of the machine's own may hold 7447.
            up = engine.run(*compose, "up", "--build", "--exit-code-from", "mission", cwd=project, timeout=900,
                            env={"WHEELMESH_LAPS": "1", "WHEELMESH_PORT": str(free_port())})
            figures["up --build s"] = time.monotonic() - start
            assert up.returncode == 0, (up.stdout + up.stderr)[-4000:]
            exits = exit_codes(engine, compose, project)
        finally:
            engine.run(*compose, "down", cwd=project, timeout=300)
    print(f"docker compose ({' '.join(compose)}): {figures}")
    # --exit-code-from stopped the rest cleanly (all named: pytest would cut a dict short)
    assert len(exits) == 7 and set(exits.values()) == {"0"}, ", ".join(f"{n} {s}" for n, s in sorted(exits.items()))
    assert (project / "secrets" / "mission.key").exists() and not (project / "secrets" / "ca.key").exists()
    assert_one_lap_recorded(project / "runs" / "compose")


SHARE_ON_B = ("odometry", "controller", "markers", "recorder", "mission")


@pytest.mark.integration
def test_a_share_of_the_compose_mesh_runs_on_another_host_against_the_hub(tmp_path_factory, docker_root: Path):
    """docs/deploy.md's compose across hosts: on host a, the router (publishing its port on
    a's address, its secrets naming it) and the sim, started as compose's containers start
    them; on host b, a copy of a's secrets and compose's own share of the services, given
    only `WHEELMESH_HUB`, in containers of a Docker engine whose traffic leaves by b
    (delay 1 ms each way)."""
    reason = unavailable_reason()
    if reason is not None:
        pytest.skip(reason)
    workdir = tmp_path_factory.mktemp("compose-hosts")
    project = copy_of_the_repository(workdir / "b" / "wheelmesh")
    with docker_engine(docker_root, keep_data=True) as engine:  # the image, built where registries are
        engine.ensure_image(project / "Dockerfile")
        compose = compose_command(engine)
        built = engine.run(*compose, "build", *SHARE_ON_B, cwd=project, timeout=900)
        assert built.returncode == 0, (built.stdout + built.stderr)[-4000:]
    with EmulatedHosts(["a", "b"], workdir / "hosts") as hosts:
        hosts.set_link(delay_ms=1)
        a = hosts.address("a")
        secrets = workdir / "a" / "secrets"
        router = hosts.start("a", ["router", "--secure", str(secrets), "--listen", f"tls/{a}:7447", "--make-secrets",
                                   "--host", a], workdir / "router.log")
        wait_for(lambda: _listening(hosts, "a", a, 7447), timeout=60, what="the router on a")
        sim = hosts.start("a", ["sim", "--secure", str(secrets), "--zenoh-mode", "client", "--connect", f"tls/{a}:7447",
                                "--lockstep", "--realtime-factor", "0"], workdir / "sim.log")
        shutil.copytree(secrets, project / "secrets")  # what the user copies from a to b
        (project / "runs" / "compose").mkdir(parents=True)
        subprocess.run(["chown", "-R", "1000:1000", str(project / "secrets"), str(project / "runs")], check=True)
        try:
            with docker_engine(docker_root, namespace=hosts.namespace("b"), keep_data=True) as engine:
                try:
                    start = time.monotonic()
                    up = engine.run(*compose, "up", "--no-deps", "--exit-code-from", "mission", *SHARE_ON_B,
                                    cwd=project, timeout=600,
                                    env={"WHEELMESH_LAPS": "1", "WHEELMESH_HUB": f"tls/{a}:7447"})
                    up_s = time.monotonic() - start
                    assert up.returncode == 0, (up.stdout + up.stderr)[-4000:]
                    exits = exit_codes(engine, compose, project)
                finally:
                    engine.run(*compose, "down", cwd=project, timeout=300)
        finally:
            for process in (sim, router):
                process.send_signal(signal.SIGINT)
            statuses = [process.wait(timeout=60) for process in (sim, router)]
    print(f"compose share on b against the hub on a (1 ms each way): up {up_s:.1f} s")
    assert len(exits) == len(SHARE_ON_B) and set(exits.values()) == {"0"}, sorted(exits.items())
    assert statuses == [0, 0], [(workdir / f"{name}.log").read_text()[-2000:] for name in ("sim", "router")]
    assert_one_lap_recorded(project / "runs" / "compose")


def _listening(hosts: EmulatedHosts, host: str, address: str, port: int) -> bool | None:
    probe = subprocess.run(["ip", "netns", "exec", hosts.namespace(host), sys.executable, "-c",
                            f"import socket; socket.create_connection(({address!r}, {port}), 1)"],
                           capture_output=True)
    return probe.returncode == 0 or None


def test_the_readme_runs_the_commands_this_test_runs():
    readme = (REPO / "README.md").read_text()
    for command in ("docker compose up --build --exit-code-from mission",
                    "WHEELMESH_LAPS=1 docker compose up --build --exit-code-from mission",
                    "docker-compose up --build --exit-code-from mission", "docker compose down"):
        assert command in readme, command
    assert Path(REPO / "docker-compose.yml").read_text().count("${WHEELMESH_LAPS:-10}") == 1
