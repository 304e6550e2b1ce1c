"""A peer's links against its hub's: a half-mesh said once per host, and again when mended
(shared/mesh/reach.py); a peer listens where its host reaches the hub from."""

import json
import logging
import time

from shared.mesh import reach
from shared.mesh.session import EPHEMERAL_LOOPBACK, build_config, free_port, listen_endpoint_toward, open_session

from conftest import wait_for


def setting(config, key):
    return json.loads(config.get_json(key))


class _Info:
    @staticmethod
    def zid():
        return "me" * 16


class _Session:
    info = _Info()


def test_the_peers_of_a_router_report_are_its_peer_sessions_with_their_hosts():
    report = {"sessions": [
        {"peer": "aa", "whatami": "peer", "links": [{"src": "tcp/10.0.1.2:7447", "dst": "tcp/10.0.3.2:50448"}]},
        {"peer": "bb", "whatami": "client", "links": [{"src": "tcp/10.0.1.2:7447", "dst": "tcp/10.0.2.2:1"}]},
        {"peer": "cc", "whatami": "peer", "links": [{"dst": "tcp/[fd00::3]:4000"}]},
    ]}
    assert reach.peers_of_router(report) == {"aa": "10.0.3.2", "cc": "fd00::3"}


def test_a_peer_the_hub_links_and_this_one_does_not_is_said_once_after_the_grace(caplog):
    watch = reach.ReachWatch(_Session(), endpoints=["tcp/10.0.1.2:7447"])
    hub = {"aa": "10.0.3.2", "bb": "10.0.3.2", "cc": "10.0.2.2", watch.me: "10.0.2.2"}
    with caplog.at_level(logging.INFO, logger="wheelmesh.reach"):
        watch.compare(hub, {"cc"}, now=0.0)
        assert not caplog.records and reach.hint() == ""
        watch.compare(hub, {"cc"}, now=reach.GRACE_S)
        watch.compare(hub, {"cc"}, now=2 * reach.GRACE_S)
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "2 peer(s) on 10.0.3.2" in warnings[0] and "tcp/10.0.1.2:7447" in warnings[0]
    assert "10.0.3.2" in reach.hint()
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="wheelmesh.reach"):
        watch.compare(hub, {"aa", "bb", "cc"}, now=3 * reach.GRACE_S)
    assert [r.getMessage() for r in caplog.records] == ["linked to peer aa on 10.0.3.2 again",
                                                        "linked to peer bb on 10.0.3.2 again"]
    assert watch.unreachable() == {} and reach.hint() == ""


def test_a_peer_that_links_within_the_grace_is_never_said(caplog):
    watch = reach.ReachWatch(_Session(), endpoints=["tcp/10.0.1.2:7447"])
    with caplog.at_level(logging.INFO, logger="wheelmesh.reach"):
        watch.compare({"aa": "10.0.3.2"}, set(), now=0.0)
        watch.compare({"aa": "10.0.3.2"}, {"aa"}, now=reach.GRACE_S - 0.1)
        watch.compare({"aa": "10.0.3.2"}, set(), now=reach.GRACE_S + 0.1)  # lost again: a new grace
    assert not caplog.records


def test_a_peer_listens_where_its_host_reaches_the_hub_from(monkeypatch):
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    assert listen_endpoint_toward(["tcp/127.0.0.1:7447"]) == EPHEMERAL_LOOPBACK
    assert listen_endpoint_toward(["tcp/localhost:7447"]) in (EPHEMERAL_LOOPBACK, "tcp/[::1]:0")
    assert listen_endpoint_toward(["tcp/no-such-host.invalid:7447"]) == EPHEMERAL_LOOPBACK
    assert listen_endpoint_toward([]) == EPHEMERAL_LOOPBACK
    # the hub serves its admin space read-only, for the peers' reach check
    assert setting(build_config(hub=True), "adminspace/permissions") == {"read": True, "write": False}


def test_a_peer_missed_past_the_repair_delay_gets_probes_that_back_off_until_it_links():
    watch = reach.ReachWatch(_Session(), endpoints=["tcp/10.0.1.2:7447"])
    hub = {"aa": "10.0.3.2", "bb": "10.0.3.2"}
    watch.compare(hub, {"bb"}, now=0.0)
    assert watch.repair_due(0.0) == [] and watch.repair_due(reach.REPAIR_AFTER_S - 0.1) == []
    first = reach.REPAIR_AFTER_S
    assert watch.repair_due(first) == ["aa"]
    assert watch.repair_due(first + reach.REPAIR_BACKOFF_S[0] - 0.1) == []  # backing off
    second = first + reach.REPAIR_BACKOFF_S[0]
    assert watch.repair_due(second) == ["aa"]
    assert watch.repair_due(second + reach.REPAIR_BACKOFF_S[0]) == []  # the second wait is longer
    assert watch.repair_due(second + reach.REPAIR_BACKOFF_S[1]) == ["aa"]
    watch.compare(hub, {"aa", "bb"}, now=100.0)  # linked: the next loss starts from the first delay
    assert watch.repair_due(100.0) == [] and watch.probes == 0
    watch.compare(hub, {"bb"}, now=200.0)
    assert watch.repair_due(200.0 + reach.REPAIR_AFTER_S) == ["aa"]


def test_a_gossip_probe_is_no_peer_to_link():
    probe = {"peer": reach.PROBE_ZID_PREFIX + "12", "whatami": "peer", "links": [{"dst": "tcp/10.0.3.2:1"}]}
    report = {"sessions": [probe]}
    assert reach.peers_of_router(report) == {}


def test_a_stopped_watch_ends_its_gossip_probe_before_the_session_closes():
    """A probe still open as a service stops (a cut just mended) used to be torn down inside
    Zenoh as the interpreter ended: the markers aborted (SIGABRT, "FATAL: exception not
    rethrown") after their clean stop. `Bus.close` stops the watch first, and the watch
    ends its probe and waits for its threads."""
    port = free_port()
    hub = open_session(build_config(hub=True, listen=[f"tcp/127.0.0.1:{port}"]))
    config = build_config(connect=[f"tcp/127.0.0.1:{port}"])
    peer = open_session(config)
    try:
        watch = reach.ReachWatch(peer, endpoints=[f"tcp/127.0.0.1:{port}"], probe_config=str(config))
        watch._probing.set()
        watch._start_thread(watch._probe, "zenoh-reach-probe", ["aa"])  # a peer that never links: it lingers
        wait_for(lambda: any(str(z).startswith(reach.PROBE_ZID_PREFIX) for z in hub.info.peers_zid()),
                 timeout=10, what="the probe linked to the hub")
        started = time.monotonic()
        watch.stop()
        assert time.monotonic() - started < reach.PROBE_LINGER_S - 1.0
        assert not any(thread.is_alive() for thread in watch._threads)
    finally:
        peer.close()
        hub.close()
