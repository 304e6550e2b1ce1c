"""The secure mesh with real sessions: mutual TLS with the certificates of `wheelmesh
secure init`, every service a client of the sim's router, whose access rules
(shared/mesh/access_control.py) let each role do its own job and nothing else."""

from __future__ import annotations

import json
import os
import queue
import stat
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import NameOID

from services.tools.supervision import ServiceProcess
from shared.contract.keys import Keys
from shared.contract.messages import (
    GroundTruth,
    Odometry,
    ResetReply,
    ResetRequest,
    ServiceStats,
    SimInfo,
    WheelCommand,
)
from shared.mesh.access_control import ROLES
from shared.mesh.bus import Bus, RequestError, encode
from shared.mesh.session import ZenohConfigError, build_config, certificate_hosts, free_port, open_session
from tests.conftest import REPO, run_cli, wait_for

pytestmark = pytest.mark.integration


def secure_init(directory: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.cli", "secure", "init", str(directory)], cwd=REPO,
                          capture_output=True, text=True, timeout=60)


@pytest.fixture(scope="module")
def secrets(tmp_path_factory) -> Path:
    directory = tmp_path_factory.mktemp("secrets")
    result = secure_init(directory)
    assert result.returncode == 0, result.stderr
    return directory


class SecureMesh:
    """A secure sim (the router, real time x5 so that time runs without participants)
    and sessions of any role connected to it."""

    def __init__(self, secrets: Path, tmp_path: Path):
        self.secrets = secrets
        self.endpoint = f"tls/127.0.0.1:{free_port()}"
        self.keys = Keys()
        self.tmp_path = tmp_path
        self.services: list[ServiceProcess] = []
        self.buses: list[Bus] = []
        self.start("sim", "--listen", self.endpoint, "--realtime-factor", "5")

    def start(self, service: str, *args: str) -> ServiceProcess:
        where = [] if "--listen" in args else ["--connect", self.endpoint]
        process = ServiceProcess(service, [service, "--secure", str(self.secrets), *where, *args],
                                 self.tmp_path / f"{service}.log")
        self.services.append(process)
        return process

    def session(self, role: str, secrets: Path | None = None) -> Bus:
        bus = Bus(open_session(build_config(connect=[self.endpoint], secure=str(secrets or self.secrets),
                                            role=role)))
        self.buses.append(bus)
        return bus

    def close(self) -> None:
        for bus in self.buses:
            bus.close()
        for service in reversed(self.services):
            service.stop()


@pytest.fixture
def secure_mesh(secrets: Path, tmp_path: Path) -> Iterator[SecureMesh]:
    mesh = SecureMesh(secrets, tmp_path)
    try:
        yield mesh
    finally:
        mesh.close()


def test_secure_init_writes_a_ca_and_a_certificate_per_role_signed_by_it(secrets: Path, tmp_path: Path):
    ca = x509.load_pem_x509_certificate((secrets / "ca.pem").read_bytes())
    for role in ROLES:
        certificate = x509.load_pem_x509_certificate((secrets / f"{role}.pem").read_bytes())
        certificate.verify_directly_issued_by(ca)
        assert certificate.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == role
        assert stat.S_IMODE(os.stat(secrets / f"{role}.key").st_mode) == 0o600
        config = json.loads((secrets / f"{role}.json5").read_text().split("\n", 1)[1])
        assert config["mode"] == ("router" if role == "router" else "client")
        assert config["transport"]["link"]["tls"]["enable_mtls"] is True
    router = json.loads((secrets / "router.json5").read_text().split("\n", 1)[1])
    assert router["access_control"]["default_permission"] == "deny"
    again = secure_init(secrets)
    assert again.returncode == 2 and again.stderr.count("\n") == 1 and "--force replaces them" in again.stderr


def _connect_quickly(config: zenoh.Config) -> None:
    config.insert_json5("connect/timeout_ms", "3000")
    open_session(config).close()


def test_no_certificate_or_one_of_another_ca_cannot_connect(secure_mesh: SecureMesh, tmp_path: Path):
    secure_mesh.session("viewer")  # the sim is up, and its own certificates are let in
    stranger = tmp_path / "stranger"
    assert secure_init(stranger).returncode == 0
    with pytest.raises(ZenohConfigError, match="Unable to connect"):
        _connect_quickly(build_config(connect=[secure_mesh.endpoint], secure=str(stranger), role="controller"))
    plain = build_config(mode="client", connect=[secure_mesh.endpoint.replace("tls/", "tcp/")])
    with pytest.raises(ZenohConfigError, match="Unable to connect"):
        _connect_quickly(plain)
    # TLS that trusts the sim, without a certificate of its own: mutual TLS refuses it.
    no_certificate = zenoh.Config()
    for key, value in (("mode", "client"), ("connect/endpoints", [secure_mesh.endpoint]),
                       ("transport/link/tls/root_ca_certificate", str(secure_mesh.secrets / "ca.pem"))):
        no_certificate.insert_json5(key, json.dumps(value))
    with pytest.raises(ZenohConfigError, match="Unable to connect"):
        _connect_quickly(no_certificate)


def test_a_markers_identity_cannot_drive_answer_for_the_sim_or_join_as_the_controller(secure_mesh: SecureMesh):
    keys = secure_mesh.keys
    viewer = secure_mesh.session("viewer")
    truths: queue.SimpleQueue[GroundTruth] = queue.SimpleQueue()
    viewer.subscribe_to(keys.ground_truth, GroundTruth, truths)
    first = wait_for(lambda: _newest(truths), timeout=30, what="ground truth through the router")
    markers = secure_mesh.session("markers")
    drive = markers.publisher(keys.cmd_wheels, must_arrive=True)
    seen = [first]

    def five_seconds_driven() -> bool:  # of sim time (x5: about 1 s of wall time, more on a loaded machine)
        drive.put(WheelCommand(left=3.0, right=3.0))
        newest = _newest(truths)
        seen.append(newest or seen[-1])
        time.sleep(0.1)
        return seen[-1].stamp_ns > first.stamp_ns + 5e9

    wait_for(five_seconds_driven, timeout=60, what="5 s of sim time")
    still = seen[-1]
    assert abs(still.x - first.x) < 0.005  # did not move (it creeps 13 um/s settling; driven: 0.15 m/s)
    # The controller's identity drives it (the rule, not the command, stopped the markers).
    controller = secure_mesh.session("controller")
    command = controller.publisher(keys.cmd_wheels, must_arrive=True)
    moved = wait_for(lambda: _moved(command, truths, first), timeout=10, what="the controller to move the robot")
    assert moved.x > first.x + 0.01

    # An impostor queryable on sim/reset gets no query; the sim's own answers.
    impostor_queries = []
    markers.session.declare_queryable(keys.sim_reset, lambda query: impostor_queries.append(query))
    mission = secure_mesh.session("mission")
    replies = list(mission.session.get(keys.sim_reset, payload=encode(ResetRequest()), timeout=5))
    assert len(replies) == 1 and replies[0].ok is not None
    assert impostor_queries == []

    # A participant's token only under its own name.
    markers.declare_token(keys.lockstep_participant("controller"))
    controller.declare_token(keys.lockstep_participant("calibrate"))
    time.sleep(1.0)  # long enough for a token to reach the router and on
    assert mission.tokens(keys.lockstep_participants) == []
    mission.declare_token(keys.lockstep_participant("mission"))  # the mission may hold the lockstep
    assert set(wait_for(lambda: mission.tokens(keys.lockstep_participants), timeout=5)) == \
        {keys.lockstep_participant("mission")}


def test_the_viewer_reads_odometry_and_can_reset_nothing(secure_mesh: SecureMesh):
    keys = secure_mesh.keys
    secure_mesh.start("odometry")
    viewer = secure_mesh.session("viewer")
    odometry: queue.SimpleQueue[Odometry] = queue.SimpleQueue()
    viewer.subscribe_to(keys.odom, Odometry, odometry)
    wait_for(lambda: _newest(odometry), timeout=30, what="odometry for the viewer")
    for key in (keys.sim_reset, keys.odom_reset):
        with pytest.raises(RequestError):
            viewer.request(key, ResetRequest(x=1.0), ResetReply if key == keys.sim_reset else Odometry, timeout=3)
    # What it may ask: the sim's description.
    assert viewer.request(keys.sim_info, None, SimInfo, timeout=5).robot == keys.robot


def test_a_secure_lap_gives_the_plain_lap_poses_to_the_last_bit(secrets: Path, tmp_path: Path):
    summaries = {}
    for name, extra in (("plain", ["--no-record"]), ("secure", ["--secure", str(secrets)])):
        run_dir = tmp_path / name
        scheme = "tls" if name == "secure" else "tcp"
        demo = run_cli("demo", "--laps", "1", "--endpoint", f"{scheme}/127.0.0.1:{free_port()}", "--run-dir",
                       str(run_dir), *extra)
        assert demo.returncode == 0, demo.stderr[-3000:]
        summaries[name] = json.loads((run_dir / "summary.json").read_text())
    plain, secure = summaries["plain"], summaries["secure"]
    for moment in ("initial", "final"):
        assert secure[moment]["true"] == plain[moment]["true"] and secure[moment]["odom"] == plain[moment]["odom"]
    assert secure["markers"] == plain["markers"] == 4
    assert (tmp_path / "secure" / "mission.rrd").stat().st_size > 100_000  # the recorder took part too


def test_secure_flags_that_cannot_work_stop_with_one_line(tmp_path: Path):
    missing = run_cli("demo", "--laps", "1", "--secure", str(tmp_path / "nothing"))
    assert missing.returncode == 2 and missing.stderr.count("\n") == 1
    assert "ca.pem is missing (create the secrets with `wheelmesh secure init" in missing.stderr
    assert secure_init(tmp_path / "s").returncode == 0
    plain = run_cli("demo", "--laps", "1", "--secure", str(tmp_path / "s"), "--endpoint", "tcp/127.0.0.1:7447")
    assert plain.returncode == 2 and "is not TLS" in plain.stderr and plain.stderr.count("\n") == 1
    # `secure init` keeps the CA's key beside the certificates; a router (compose's container
    # mounts its folder read-write) refuses to start with it there.
    router = run_cli("router", "--secure", str(tmp_path / "s"), "--listen", "tls/127.0.0.1:0", timeout=60)
    assert router.returncode == 2 and router.stderr.count("\n") == 1, router.stderr
    assert f"{tmp_path / 's' / 'ca.key'}: the CA's key is in the router's --secure folder" in router.stderr


def test_a_router_makes_secrets_naming_its_host_and_refuses_ones_that_do_not(tmp_path: Path):
    """Compose's router on a host the others reach by address (docs/deploy.md): its secrets
    must name that address, or every service of another host is refused by TLS."""
    secrets, log = tmp_path / "s", tmp_path / "router.log"
    with log.open("wb") as out:
        router = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "router", "--secure", str(secrets), "--make-secrets",
             "--host", "10.9.8.7", "--listen", f"tls/127.0.0.1:{free_port()}"],
            cwd=REPO, stdout=out, stderr=subprocess.STDOUT)
    try:
        wait_for(lambda: "routing; listening" in log.read_text() or router.poll() is not None, timeout=60,
                 what="the router up")
    finally:
        router.terminate()
        router.wait(timeout=30)
    output = log.read_text()
    assert router.returncode == 0, output
    assert "for localhost, 127.0.0.1, ::1, sim, router, 10.9.8.7 (no CA key kept)" in output
    for role in ROLES:
        named = certificate_hosts(x509.load_pem_x509_certificate((secrets / f"{role}.pem").read_bytes()))
        assert {"10.9.8.7", "localhost", "router"} <= set(named), role
    other = run_cli("router", "--secure", str(secrets), "--make-secrets", "--host", "robot.lan", "--listen",
                    "tls/127.0.0.1:0", timeout=60)
    assert other.returncode == 2 and other.stderr.count("\n") == 1, other.stderr
    assert f"name localhost, sim, router, 127.0.0.1, ::1, 10.9.8.7, not robot.lan: delete {secrets}" in other.stderr
    alone = run_cli("router", "--secure", str(secrets), "--host", "robot.lan", timeout=60)
    assert alone.returncode == 2 and "give both" in alone.stderr and alone.stderr.count("\n") == 1


def _newest(samples: queue.SimpleQueue):
    newest = None
    while not samples.empty():
        newest = samples.get_nowait()
    return newest


def _moved(command, truths: queue.SimpleQueue, first: GroundTruth) -> GroundTruth | None:
    command.put(WheelCommand(left=3.0, right=3.0))
    newest = _newest(truths)
    return newest if newest is not None and newest.x > first.x + 0.01 else None


def test_a_cut_or_foreign_secret_of_a_client_role_is_refused_at_once_naming_the_file(secrets: Path, tmp_path: Path):
    """A client connects lazily, so a cut key used to wait out the 30 s connect timeout and
    then say "Unable to connect ... Timeout!"; every secret a role holds is read first."""
    other = tmp_path / "other"
    assert secure_init(other).returncode == 0
    cut, foreign = tmp_path / "cut", tmp_path / "foreign"
    for directory in (cut, foreign):
        directory.mkdir()
        for path in secrets.iterdir():
            (directory / path.name).write_bytes(path.read_bytes())
    key = (cut / "odometry.key").read_bytes()
    (cut / "odometry.key").write_bytes(key[: len(key) // 2])
    (foreign / "odometry.pem").write_bytes((other / "odometry.pem").read_bytes())
    (foreign / "odometry.key").write_bytes((other / "odometry.key").read_bytes())
    for directory, words in ((cut, "odometry.key is not a PEM private key"),
                             (foreign, "odometry.pem was not issued by its ca.pem")):
        started = time.monotonic()
        odometry = subprocess.run([sys.executable, "-m", "services.cli", "odometry", "--secure", str(directory),
                                   "--connect", f"tls/127.0.0.1:{free_port()}"], cwd=REPO, capture_output=True,
                                  text=True, timeout=60)
        assert odometry.returncode == 2 and words in odometry.stderr, odometry.stderr
        assert odometry.stderr.count("\n") == 1 and time.monotonic() - started < 10


def test_a_wildcard_stats_query_is_answered_by_every_service(secure_mesh: SecureMesh):
    """`wheelmesh/<robot>/*/stats` got only the sim's answer: the services replied on the
    query's wildcard key, which the router's reply rules (one key each) refuse. They reply
    on their own key now."""
    keys = secure_mesh.keys
    for service in ("odometry", "controller", "markers"):
        secure_mesh.start(service)
    viewer = secure_mesh.session("viewer")
    for service in ("odometry", "controller", "markers"):
        viewer.request_when_answering(keys.stats(service), None, ServiceStats, timeout=30)
    answered = {stats.service for stats in viewer.request_all(f"{keys.prefix}/*/stats", None, ServiceStats, timeout=5)}
    assert answered == {"sim", "odometry", "controller", "markers"}, answered
