"""The registry of keys (shared/contract/streams.py) is the contract: `Keys`, the access
rules, the MCAP recorder's channels, docs/contract.md and `wheelmesh contract --json`
say the same."""

from __future__ import annotations

import json
import re

from shared.contract.keys import Keys
from shared.contract.mcap_format import recorded_streams
from shared.contract.streams import BATCH, NEWEST_ROW, QUERY, STREAM, STREAMS, TOKEN
from shared.mesh.access_control import PUBLISH, SERVE, TOKENS, rules_table

from conftest import REPO, run_cli

KEYS = Keys("r")
REGISTRY = {stream.suffix: stream for stream in STREAMS}
PLACEHOLDER = re.compile(r"<[^>]+>")


def suffix(key: str) -> str:
    return key.removeprefix(f"{KEYS.prefix}/")


def keys_suffixes() -> set[str]:
    """Every key `Keys` builds, with its placeholders back (`<name>`, `<epoch>`, `<service>`)."""
    found = set()
    for name in dir(Keys):
        if name.startswith("_") or name in ("robot", "prefix", "everything"):
            continue
        attribute = getattr(Keys, name)
        if isinstance(attribute, property):
            key = suffix(attribute.fget(KEYS))
            if key.endswith("/*"):  # the wildcards of the sim's watchers: the registry names one of them
                continue
            found.add(key)
        elif callable(attribute):
            found.add(suffix(attribute(KEYS, "<x>")))
    return {key.replace("<x>", "<>") for key in found}


def test_keys_build_every_key_of_the_registry_and_no_other():
    registry = {PLACEHOLDER.sub("<>", key) for key in REGISTRY}
    assert keys_suffixes() == registry


def test_each_role_may_publish_answer_and_declare_what_the_registry_says_it_owns():
    for stream in STREAMS:
        if stream.owner.startswith("<"):
            continue
        allowed = {STREAM: PUBLISH, BATCH: PUBLISH, NEWEST_ROW: PUBLISH, QUERY: SERVE, TOKEN: TOKENS}[stream.kind]
        wanted = stream.suffix.replace("<epoch>", "*").replace("<name>", "*")
        assert wanted in allowed.get(stream.owner, ()), (stream.suffix, stream.owner)
    registry = {PLACEHOLDER.sub("*", key) for key in REGISTRY}
    for rules in (PUBLISH, SERVE, TOKENS):
        for role, suffixes in rules.items():
            for key in suffixes:
                general = re.sub(r"^@lockstep/(horizon|participants)/\w+$", r"@lockstep/\1/*", key)
                general = re.sub(r"^\w+/stats$", "*/stats", general)
                assert general in registry, (role, key)


def test_the_mcap_recorder_writes_the_streams_the_registry_marks_recorded():
    recorded = {stream.suffix: stream.message for stream in STREAMS if stream.recorded}
    assert {suffix(key): message for key, message in recorded_streams(KEYS).items()} == recorded


def test_the_docs_contract_table_lists_every_key_of_the_registry():
    table = (REPO / "docs" / "contract.md").read_text()
    documented = set()
    for row in re.findall(r"(?m)^\| (`[^|]+`) \|", table):
        documented |= set(re.findall(r"`([^`]+)`", row))
    assert documented == set(REGISTRY)


def test_the_security_page_shows_the_access_rules_as_they_are():
    """docs/security.md's table is made from the rules (a copy by hand had lost
    `@lockstep/state`, `@lockstep/odom` and the ros2 and estimator roles)."""
    assert rules_table() in (REPO / "docs" / "security.md").read_text()


def test_wheelmesh_contract_json_gives_every_key_and_the_schema_of_its_messages():
    result = run_cli("contract", "--json", timeout=60)
    assert result.returncode == 0, result.stderr
    contract = json.loads(result.stdout)
    assert [key["key"] for key in contract["keys"]] == [stream.suffix for stream in STREAMS]
    for key in contract["keys"]:
        for message in (key["message"], key["request"]):
            assert message is None or contract["schemas"][message]["type"] == "object", message
    horizon = contract["schemas"]["Horizon"]
    assert {"until_ns", "commands", "wake_ns", "paused"} <= horizon["properties"].keys()
    assert len(contract["lockstep"]) >= 5
