"""The Zenoh flags: defaults that let services started by hand find each other."""

import json

import pytest

from shared.mesh.session import DEFAULT_ENDPOINT, ZenohConfigError, build_config


def setting(config, key):
    return json.loads(config.get_json(key))


def test_by_hand_the_sim_listens_on_7447_and_the_others_connect_there(monkeypatch):
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    hub, service = build_config(hub=True), build_config()
    assert DEFAULT_ENDPOINT == "tcp/127.0.0.1:7447"
    assert setting(hub, "listen/endpoints") == [DEFAULT_ENDPOINT]
    assert setting(service, "connect/endpoints") == [DEFAULT_ENDPOINT]
    assert setting(service, "listen/endpoints") == ["tcp/127.0.0.1:0"]  # loopback only
    for config in (hub, service):
        assert setting(config, "scouting/multicast/enabled") is False
        # One dialer per pair of peers (session.py says why; tests/test_hosts.py's cut laps)
        assert setting(config, "scouting/gossip/autoconnect_strategy")["peer"]["to_peer"] == "greater-zid"


def test_flags_and_files_override_the_defaults(tmp_path, monkeypatch):
    monkeypatch.delenv("ZENOH_CONFIG", raising=False)
    client = build_config(mode="client", connect=["tcp/10.0.0.5:7447"])
    assert setting(client, "mode") == "client"
    assert setting(client, "connect/endpoints") == ["tcp/10.0.0.5:7447"]
    path = tmp_path / "zenoh.json5"
    path.write_text('{ mode: "peer", listen: { endpoints: ["tcp/127.0.0.1:9999"] } }')
    monkeypatch.setenv("ZENOH_CONFIG", str(path))
    from_env = build_config()
    assert setting(from_env, "listen/endpoints") == ["tcp/127.0.0.1:9999"]


def test_a_broken_config_file_is_one_clear_error(tmp_path):
    path = tmp_path / "broken.json5"
    path.write_text("{ mode: ")
    with pytest.raises(ZenohConfigError, match="cannot load Zenoh config"):
        build_config(config_file=str(path))


def test_a_secure_client_of_a_hub_its_certificates_do_not_name_is_refused_at_once(tmp_path):
    from services.tools.certificates import HOSTS, subject_names, write_secrets

    write_secrets(tmp_path, subject_names([*HOSTS, "10.7.1.2", "hub.example"]), days=1)
    for endpoint in ("tls/10.7.1.2:7447", "tls/hub.example:7447", "tls/127.0.0.1:7447"):
        build_config(connect=[endpoint], secure=str(tmp_path), role="odometry")
    with pytest.raises(ZenohConfigError, match=r"not 10\.7\.1\.3 \(the hub's host in tls/10\.7\.1\.3:7447\).*"
                                               r"secure init DIR --host 10\.7\.1\.3"):
        build_config(connect=["tls/10.7.1.3:7447"], secure=str(tmp_path), role="odometry")
