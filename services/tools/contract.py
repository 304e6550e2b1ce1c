"""`wheelmesh contract [--json]`: the wire contract as data, enough to write a node in any
language with a Zenoh binding and a msgpack library: every key (from the registry,
shared/contract/streams.py), who owns it, its message's JSON Schema (msgspec makes them
from the Structs themselves), and the lockstep protocol step by step."""

from __future__ import annotations

import argparse
import json

import msgspec

from shared.contract.keys import ROOT
from shared.contract.streams import STREAMS

ENCODING = "application/msgpack (a map of field name -> value per message)"
LOCKSTEP = (
    "Declare a publisher on `@lockstep/horizon/<name>`, let your links settle, then declare the liveliness token "
    "`@lockstep/participants/<name>`: from then on the sim holds time at its current tick until you promise.",
    "Subscribe to `state`: batches of rows in columns, one row per tick; skip rows whose stamp you already have "
    "(the sim publishes its current tick again while it waits); a new `epoch` is a new sim run (stamps from 0).",
    "Promise with a Horizon on `@lockstep/horizon/<name>`: `until_ns` says nothing more comes from you for the ticks "
    "stamped before it; `commands` [{start_ns, left, right}] are the wheel rates (rad/s) of those ticks from each "
    "start on. The sim steps every tick stamped below the smallest live promise and waits only there.",
    "Tick k is at sim time floor(k * steps_per_tick * 1e9 / physics_hz) ns (`sim/info`: physics_hz, control_hz; "
    "steps_per_tick = physics_hz / control_hz). The sim publishes a batch every `--batch` ticks and before it "
    "waits; `wake_ns` in a promise asks for the rows as soon as the sim reaches that stamp: they come at once on "
    "`@lockstep/state` (subscribe to it too; its rows come again in `state`), their odometry on `@lockstep/odom`, "
    "and a wait on such participants alone sends only those.",
    "When the sim publishes a tick again (it waited 1 s for you), send your last promise again: one published as a "
    "link came up can have found no subscriber.",
    "`paused: true` holds time still on purpose (the sim waits up to --pause-timeout, 120 s); a promise left "
    "unanswered for --lockstep-timeout (10 s) drops you from the barrier until you promise past the current tick.",
    "Leave by undeclaring the token (or closing the session): your plan goes with you.",
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="for programs: keys, schemas and the lockstep protocol")


def contract() -> dict:
    types = sorted({t for s in STREAMS for t in (s.message, s.request) if t is not None}, key=lambda t: t.__name__)
    _references, components = msgspec.json.schema_components(types, ref_template="#/schemas/{name}")
    return {
        "prefix": f"{ROOT}/<robot>/",
        "encoding": ENCODING,
        "units": "SI (m, s, rad, rad/s); stamps: integer ns of sim time; frames REP-103/REP-105",
        "keys": [{"key": s.suffix, "kind": s.kind, "owner": s.owner, "purpose": s.purpose,
                  "message": s.message.__name__ if s.message else None,
                  "request": s.request.__name__ if s.request else None, "recorded": s.recorded} for s in STREAMS],
        "schemas": components,
        "lockstep": list(LOCKSTEP),
    }


def run(args: argparse.Namespace) -> int:
    data = contract()
    if args.json:
        print(json.dumps(data, indent=2))
        return 0
    print(f"Every key is under {data['prefix']}; payloads are {data['encoding']}; {data['units']}.\n")
    print(f"{'key':<32}{'kind':<18}{'owner':<12}{'message':<18}{'request':<16}purpose")
    for key in data["keys"]:
        print(f"{key['key']:<32}{key['kind']:<18}{key['owner']:<12}{key['message'] or '-':<18}"
              f"{key['request'] or '-':<16}{key['purpose']}")
    print("\nLockstep, step by step:")
    for number, step in enumerate(data["lockstep"], 1):
        print(f"  {number}. {step}")
    print(f"\n{len(data['schemas'])} message schemas: `wheelmesh contract --json`")
    return 0
