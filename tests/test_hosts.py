"""The mesh across three emulated hosts (network namespaces joined through a "wan"
namespace and its userspace delay line, services/tools/emulated_hosts.py), each service
started with the flags a user types: the sim on a, odometry, controller and mission on b,
markers and both recorders on c (services/tools/hosts_lap.py). As root."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import quote

import pytest

from services.tools.emulated_hosts import EmulatedHosts, unavailable_reason
from services.tools.hosts_lap import HOSTS, HostLap, lap_across_hosts, wait_for_markers
from services.tools.hosts_lap import final_poses as poses
from shared.contract.mcap_format import read_log
from shared.contract.messages import StateBatch
from tests.browser import HeadlessPage, chromium_binary
from tests.recordings import stamps_of
from tests.test_viewer import WINDOW, _vulkan_software_driver, check_course_view

pytestmark = [pytest.mark.integration, pytest.mark.xdist_group("hosts")]


def assert_whole(lap: HostLap) -> None:
    """The lap completed with its four drive markers and its closure, every service stopped
    cleanly, the recordings written."""
    assert lap.status == 0, lap.failure()
    labels = sorted(m["label"] for m in lap.markers() if m["label"].startswith("lap"))
    assert labels == [f"lap 1 leg {i}" for i in range(1, 5)], labels
    closure = lap.summary["closure"]
    assert closure["true_distance_from_start_m"] < 0.01 and closure["odom_error_m"] < 0.01, closure
    assert lap.service_status == dict.fromkeys(lap.service_status, 0), (lap.service_status, lap.failure())
    assert lap.outputs["rrd"].stat().st_size > 0 and lap.outputs["mcap"].stat().st_size > 0


@pytest.fixture(scope="module")
def hosts(tmp_path_factory: pytest.TempPathFactory) -> Iterator[EmulatedHosts]:
    reason = unavailable_reason()
    if reason is not None:
        pytest.skip(reason)
    with EmulatedHosts(HOSTS, tmp_path_factory.mktemp("hosts")) as emulated:
        yield emulated


@pytest.fixture(scope="module")
def uncut(hosts: EmulatedHosts, tmp_path_factory: pytest.TempPathFactory) -> HostLap:
    """A closed-loop lap without delay, loss or cut: what every other lap must equal."""
    hosts.set_link()
    lap = lap_across_hosts(hosts, tmp_path_factory.mktemp("uncut"))
    assert_whole(lap)
    return lap


@pytest.fixture
def link_reset(hosts: EmulatedHosts) -> Iterator[None]:
    hosts.set_link()
    yield
    hosts.set_link()


def test_default_flags_across_hosts_with_delay_and_loss_give_the_uncut_poses_to_the_bit(
        hosts: EmulatedHosts, uncut: HostLap, tmp_path: Path, link_reset: None):
    hosts.set_link(delay_ms=5, loss=0.01)
    lap = lap_across_hosts(hosts, tmp_path / "slow")
    assert_whole(lap)
    assert poses(lap.summary) == poses(uncut.summary)
    print(f"closed loop, one lap across 3 hosts: {uncut.wall_s:.1f} s at 0 ms, {lap.wall_s:.1f} s at 5 ms + 1 % loss")


def recorded_ticks(lap: HostLap) -> tuple[list[int], list[int], int]:
    """The ticks of the sim's state in the MCAP recording and of the robot in the .rrd, and
    the tick of the mission's final instant."""
    stamps = {tick: stamp for _t, _s, batch in read_log(lap.outputs["mcap"], {"state": StateBatch})
              for tick, stamp in zip(batch.tick, batch.stamp_ns, strict=True)}
    rrd = set(stamps_of(lap.outputs["rrd"], "/world/robot", "tick"))
    final_ns = lap.summary["final"]["stamp_ns"]
    return sorted(stamps), sorted(rrd), max(tick for tick, stamp in stamps.items() if stamp <= final_ns)


def holes(ticks: list[int]) -> int:
    return ticks[-1] - ticks[0] + 1 - len(ticks)


def counted_as_missed(log: str) -> int:
    """The state ticks the MCAP recorder said never came (`... lost for good on state ticks`)."""
    return sum(int(found) for found in re.findall(r"(\d+) lost for good on state ticks", log))


@pytest.mark.parametrize(("host", "kind", "cut_s"), [
    ("b", "both ways", 1.0), ("b", "both ways", 3.0), ("b", "both ways", 5.0), ("b", "one way", 3.0),
    ("c", "both ways", 5.0), ("b", "both ways", 40.0)])
def test_a_silent_cut_of_a_host_mid_lap_loses_nothing_the_mesh_still_holds(
        hosts: EmulatedHosts, uncut: HostLap, tmp_path: Path, link_reset: None, host: str, kind: str, cut_s: float):
    """b holds the odometry and the controller, c the markers and both recorders; a one-way
    cut drops only what b sends. The Rerun recorder fetches what it missed from the sim's
    history; the MCAP recorder records what came, and counts the ticks that did not."""
    def cut(emulated: EmulatedHosts, markers: Path) -> None:
        wait_for_markers(markers, 2)  # the lap's first drive is under way
        emulated.set_link(**({"cut": [host]} if kind == "both ways" else {"cut_from": [host]}))  # links stay up
        time.sleep(cut_s)
        emulated.set_link()

    lap = lap_across_hosts(hosts, tmp_path / "cut", during=cut)
    assert_whole(lap)
    assert poses(lap.summary) == poses(uncut.summary), lap.log("odometry")[-3000:]
    assert "lost for good" not in lap.log("odometry") + lap.log("controller")
    mcap, rrd, final = recorded_ticks(lap)
    assert rrd == list(range(0, rrd[-1] + 1)), f"the Rerun recording: {holes(rrd)} tick(s) missing"
    assert mcap[0] == 0 and holes(mcap) == counted_as_missed(lap.log("record")), lap.log("record")[-2000:]
    assert rrd[-1] >= final and mcap[-1] >= final  # the whole mission
    if host == "b":  # the recorders' host was not cut
        assert holes(mcap) == 0
    print(f"{host} cut silently {kind} for {cut_s:g} s mid-lap: {lap.wall_s:.1f} s against {uncut.wall_s:.1f} s, "
          f"same poses, ticks 0-{final} recorded whole in the .rrd, {holes(mcap)} counted missing in the MCAP")


LINKED_PEER = """
import json, logging, os, sys, time
from shared.mesh.session import build_config, open_session
logging.basicConfig(level=logging.INFO)
session = open_session(build_config(connect=[sys.argv[1]]))
session.declare_subscriber("relink/**", lambda sample: None)
session.liveliness().declare_token(f"relink/{session.info.zid()}")
publisher = session.declare_publisher(f"relink/{session.info.zid()}")
while True:  # the peers this one links, for the test to read; traffic, as a service has
    linked = {"me": str(session.info.zid()), "peers": sorted(str(z) for z in session.info.peers_zid())}
    with open(sys.argv[2] + ".tmp", "w") as file:
        json.dump(linked, file)
    os.replace(sys.argv[2] + ".tmp", sys.argv[2])
    publisher.put(b"tick")
    time.sleep(0.2)
"""


def test_peers_link_again_after_every_silent_cut(hosts: EmulatedHosts, tmp_path: Path, link_reset: None):
    """Four peers on b, four on c, linked through a hub on a by gossip; b cut silently for
    5 s, eight times. A cut can close a link on one side only, and Zenoh's gossip does not
    dial it again; each peer's reach watch mends it with a gossip probe
    (shared/mesh/reach.py). Without the probe, about one cut in twelve left a pair unlinked."""
    hub = f"tcp/{hosts.address('a')}:7447"
    processes = [hosts.run("a", [sys.executable, "-c", "import time; from shared.mesh.session import build_config, "
                                 f"open_session; session = open_session(build_config(hub=True, listen=['{hub}'])); "
                                 "time.sleep(3600)"], tmp_path / "hub.log")]
    files = [tmp_path / f"{host}{i}.json" for host in "bc" for i in range(4)]
    processes += [hosts.run(path.name[0], [sys.executable, "-c", LINKED_PEER, hub, str(path)], path.with_suffix(".log"))
                  for path in files]

    def unlinked() -> dict[str, list[str]] | None:
        try:
            views = [json.loads(path.read_text()) for path in files]
        except (OSError, ValueError):
            return None  # not started yet
        everyone = {view["me"] for view in views}
        missing = {view["me"][:8]: sorted(z[:8] for z in everyone - {view["me"]} - set(view["peers"]))
                   for view in views}
        return {me: them for me, them in missing.items() if them}

    def wait_linked(timeout: float) -> float:
        started = time.monotonic()
        while (missing := unlinked()) != {}:
            if time.monotonic() - started > timeout:
                logs = "".join(path.with_suffix(".log").read_text()[-600:] for path in files)
                pytest.fail(f"peers unlinked {timeout:g} s after the cut: {missing}\n{logs}")
            time.sleep(0.2)
        return time.monotonic() - started

    relinked = []
    try:
        wait_linked(30)
        for _ in range(8):
            hosts.set_link(cut=["b"])
            time.sleep(5)
            hosts.set_link()
            relinked.append(wait_linked(20))
            time.sleep(1)
    finally:
        for process in processes:  # the hub's port is the sim's in the other tests
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
    probes = sum(path.with_suffix(".log").read_text().count("gossip probe") for path in files)
    print(f"8 silent cuts of 5 s: every pair of 8 peers linked again within {max(relinked):.1f} s "
          f"({probes} gossip probes)")


def test_hosts_that_cannot_reach_each_other_are_named_within_seconds_and_clients_get_through(
        hosts: EmulatedHosts, uncut: HostLap, tmp_path: Path, link_reset: None):
    """b and c both reach the sim's host, not each other (a firewall between two subnets):
    as peers, the mission says so in one line within seconds instead of waiting a minute
    for the markers; as clients of the sim's router, the same lap completes."""
    hosts.set_link(block=[("b", "c"), ("c", "b")])
    lap = lap_across_hosts(hosts, tmp_path / "peers", timeout=60)
    assert lap.status == 1, lap.failure()
    assert lap.wall_s < 30, lap.wall_s
    # Its one error line (Zenoh's own warnings of links it cannot make may come after it).
    (error,) = [line for line in lap.log("mission").splitlines() if line.startswith("wheelmesh mission: error:")]
    assert f"no link to the peers on {hosts.address('c')}" in error, error
    assert f"peer(s) on {hosts.address('b')}" in lap.log("markers")
    as_clients = lap_across_hosts(hosts, tmp_path / "clients", client=True)
    assert_whole(as_clients)
    assert poses(as_clients.summary) == poses(uncut.summary)


@pytest.mark.parametrize("router", [False, True], ids=["peers", "a-router-per-host"])
def test_each_host_starts_its_share_with_up_only(hosts: EmulatedHosts, uncut: HostLap, tmp_path: Path,
                                                 link_reset: None, router: bool):
    """`up --only sim --endpoint tcp/<a>:7447` on a, `up --only odometry,controller --connect
    tcp/<a>:7447` on b, the markers and recorders likewise on c (with `--router`: each of b
    and c with a router of its own linked to the sim's, its services that router's clients)."""
    hosts.set_link(delay_ms=1)
    lap = lap_across_hosts(hosts, tmp_path / "shares", by_up=True, router=router)
    assert_whole(lap)
    assert poses(lap.summary) == poses(uncut.summary)
    if router:
        assert "router pid" in lap.log("up.b") and "--zenoh-mode client" not in lap.log("up.a")


def test_a_secure_mesh_across_hosts_whose_certificates_name_the_hub(hosts: EmulatedHosts, tmp_path: Path,
                                                                     link_reset: None):
    """Mutual TLS across the hosts, every service a client of the sim's router and its
    access rules, the certificates made with `secure init --host <a>` (TLS verifies the
    hub's name; nothing switches it off); open loop, with delay and loss."""
    secrets = tmp_path / "secrets"
    made = subprocess.run([sys.executable, "-m", "services.cli", "secure", "init", str(secrets), "--host",
                           hosts.address("a")], capture_output=True, text=True)
    assert made.returncode == 0, made.stderr
    hosts.set_link(delay_ms=2, loss=0.01)
    lap = lap_across_hosts(hosts, tmp_path / "secure", mode="open-loop", secure=secrets)
    assert_whole(lap)
    plain = lap_across_hosts(hosts, tmp_path / "plain", mode="open-loop")
    assert_whole(plain)
    assert poses(lap.summary) == poses(plain.summary)
    print(f"open loop, one lap across 3 hosts at 2 ms + 1 % loss: secure {lap.wall_s:.1f} s, "
          f"plain {plain.wall_s:.1f} s")


VIEWER_PORT = 9877
SCREENSHOT = """
import sys, time
from rerun.experimental import ViewerClient
deadline = time.monotonic() + 60
while True:
    try:
        client = ViewerClient.connect(sys.argv[1])
        client.get_location()
        break
    except Exception:
        if time.monotonic() > deadline:
            raise
        time.sleep(0.5)
time.sleep(float(sys.argv[3]))  # the recording streams in
client.save_screenshot(sys.argv[2])
"""


@pytest.mark.skipif(not _vulkan_software_driver(), reason="needs mesa-vulkan-drivers (`.ci/run` installs it)")
def test_the_live_run_opens_in_a_viewer_on_another_host(hosts: EmulatedHosts, tmp_path: Path, link_reset: None):
    """The recorder on c serves the recording as it is written (`--serve`); a Rerun viewer on
    b connects to it across the network (`rerun --connect rerun+http://<c>:9876/proxy`) and
    shows the truth and the estimate along the whole course; so does Rerun's web viewer,
    served on b (`rerun --serve-web <c's URL>`), in a headless Chromium on b whose page
    connects to the recorder on c itself."""
    hosts.set_link(delay_ms=2)
    png = tmp_path / "from-b.png"
    web = tmp_path / "from-b-web.png"
    in_a_browser: list[bool] = []

    def look_from_b(emulated: EmulatedHosts) -> None:
        recording = f"rerun+http://{emulated.address('c')}:9876/proxy"
        viewer = emulated.run("b", [sys.executable, "-m", "rerun", "--headless", "--port", str(VIEWER_PORT),
                                    "--window-size", "x".join(map(str, WINDOW)), "--connect", recording],
                              tmp_path / "viewer.log")
        try:
            shot = subprocess.run(["ip", "netns", "exec", emulated.namespace("b"), sys.executable, "-c", SCREENSHOT,
                                   f"rerun+http://127.0.0.1:{VIEWER_PORT}/proxy", str(png), "5"],
                                  capture_output=True, text=True, timeout=120)
            assert shot.returncode == 0, shot.stderr[-2000:]
        finally:
            os.killpg(viewer.pid, signal.SIGTERM)
            viewer.wait(timeout=20)
        if chromium_binary() is not None:  # `.ci/run` installs it
            in_a_browser.append(open_in_a_browser_on_b(emulated, recording, web, tmp_path))

    lap = lap_across_hosts(hosts, tmp_path / "watched", mode="open-loop", recorder_args=("--serve",),
                           after=look_from_b)
    assert_whole(lap)
    check_course_view(png)
    if in_a_browser:
        assert in_a_browser == [True], "the web viewer never showed the course"
        check_course_view(web)


WEB_VIEWER_PORT = 9090


def shows_the_course(png: Path) -> bool:
    try:
        check_course_view(png)
    except AssertionError:
        return False
    return True


def open_in_a_browser_on_b(hosts: EmulatedHosts, recording: str, png: Path, logs: Path) -> bool:
    """b serves Rerun's web viewer for `recording` (`rerun --serve-web <URL>`) and opens it in
    a headless Chromium, whose page connects to the recording's server itself."""
    pages = hosts.run("b", [sys.executable, "-m", "rerun", "--serve-web", "--web-viewer-port", str(WEB_VIEWER_PORT),
                            recording], logs / "web-viewer.log")
    page = None
    try:
        time.sleep(3.0)  # listening
        # WebGL, on Chromium's SwiftShader (WebGPU there would take a software Vulkan).
        url = f"http://127.0.0.1:{WEB_VIEWER_PORT}/?url={quote(recording, safe='')}&renderer=webgl"
        page = HeadlessPage(url, WINDOW, netns=hosts.namespace("b"))
        # The page compiles the viewer's WASM first (10 to 30 s here), then streams.
        return page.screenshot_when(png, shows_the_course, timeout=150)
    finally:
        if page is not None:
            page.close()
        os.killpg(pages.pid, signal.SIGTERM)
        pages.wait(timeout=20)
