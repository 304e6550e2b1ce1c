"""Who may do what in a secure mesh: the roles, and the Zenoh access-control rules the
router enforces for them (default deny), by the common name of each role's certificate.

Every secure session is a client of one router (the sim's session, or `wheelmesh
router`): an ACL filters only on the node that holds it, and clients never link to each
other. The router checks what arrives from each client (ingress): there a role may only
publish its own streams, answer its own services, declare its own liveliness tokens and
ask what its job needs. What leaves the router (egress) to an authenticated member is
allowed. Keys are written for any robot (`wheelmesh/*/...`); `**` does not cover the
verbatim `@lockstep` chunk, so the lockstep keys are named on their own.
"""

from __future__ import annotations

from typing import Any

from shared.contract.keys import ROOT

ROLES = ("sim", "odometry", "controller", "markers", "recorder", "record", "replay", "mission", "calibrate", "viewer",
         "router", "ros2", "estimator")
PARTICIPANTS = ("controller", "calibrate", "mission", "ros2")  # may join the lockstep, each under its own name
# (the mission only to hold it while it sets a run up; the ROS 2 bridge with `--lockstep`)

# Per role, key suffixes under wheelmesh/<robot>/: what it may put, and what it may answer
# (declare a queryable on, reply on).
PUBLISH: dict[str, tuple[str, ...]] = {
    "sim": ("clock", "joint_states", "ground_truth", "state", "@lockstep/state"),
    "odometry": ("odom", "odom/batch", "tf/odom/base_link", "@lockstep/odom"),
    "controller": ("cmd/wheels", "controller/status", "@lockstep/horizon/controller"),
    "calibrate": ("cmd/wheels", "@lockstep/horizon/calibrate"),
    "markers": ("markers/added",),
    "mission": ("@lockstep/horizon/mission",),  # only to say it holds time on purpose (Horizon.paused)
    "ros2": ("cmd/wheels", "@lockstep/horizon/ros2"),  # the ROS 2 bridge: what ROS nodes command
    "estimator": ("estimate/*/batch",),  # an estimator of your own, beside the odometry
    # A replay publishes recorded streams again: as trusted as the sim (the rules do not
    # tell robots apart, so it could replay onto a live robot's keys).
    "replay": ("clock", "joint_states", "ground_truth", "state", "odom", "odom/batch", "tf/odom/base_link",
               "cmd/wheels", "controller/status", "markers/added"),
}
SERVE: dict[str, tuple[str, ...]] = {
    "sim": ("sim/info", "sim/reset", "sim/history", "sim/stats"),
    "odometry": ("odom/reset", "odom/pose", "odom/history", "odometry/stats"),
    "controller": ("controller/goals", "controller/stats", "odom/resume"),
    "markers": ("markers", "markers/mark", "markers/stats", "odom/resume"),
    "recorder": ("recorder/stats",),
    "record": ("record/stats",),
    "ros2": ("ros2/stats",),
    "estimator": ("estimator/stats",),
}
TOKENS: dict[str, tuple[str, ...]] = {
    "sim": ("sim/alive/*",),
    **{role: (f"@lockstep/participants/{role}",) for role in PARTICIPANTS},
}
# What anyone in the mesh may ask: descriptions, histories, poses, the markers, statistics.
READ_QUERIES = ("sim/info", "sim/history", "odom/history", "odom/pose", "odom/resume", "markers", "*/stats")
# Requests that change something, by who may send them.
COMMAND_QUERIES: dict[str, tuple[str, ...]] = {
    "mission": ("sim/reset", "odom/reset", "controller/goals", "markers/mark"),
    "calibrate": ("sim/reset", "odom/reset"),
    "controller": ("markers/mark",),  # a marker after each drive
    "ros2": ("markers/mark",),  # /mark_position
    "replay": ("odom/reset",),  # to start the odometry at a recorded pose
}
EVERYTHING = (f"{ROOT}/**", f"{ROOT}/*/@lockstep/**")
ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable", "liveliness_token",
                "declare_liveliness_subscriber", "liveliness_query"]
LISTENING = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]


def _keys(suffixes: tuple[str, ...]) -> list[str]:
    return [f"{ROOT}/*/{suffix}" for suffix in suffixes]


def access_control() -> dict[str, Any]:
    """The router's `access_control` section (zenoh 1.10), as a JSON-able dict."""
    rules: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def allow(rule_id: str, roles: tuple[str, ...], flows: list[str], messages: list[str], keys: list[str]) -> None:
        rules.append({"id": rule_id, "permission": "allow", "flows": flows, "messages": messages, "key_exprs": keys})
        policies.append({"rules": [rule_id], "subjects": list(roles)})

    allow("listen", ROLES, ["ingress"], LISTENING, list(EVERYTHING))
    allow("read-queries", ROLES, ["ingress"], ["query"], _keys(READ_QUERIES))
    allow("deliver", ROLES, ["egress"], ALL_MESSAGES, list(EVERYTHING))
    for role, suffixes in PUBLISH.items():
        allow(f"{role}-publishes", (role,), ["ingress"], ["put"], _keys(suffixes))
    for role, suffixes in SERVE.items():
        allow(f"{role}-serves", (role,), ["ingress"], ["declare_queryable", "reply"], _keys(suffixes))
    for role, suffixes in TOKENS.items():
        allow(f"{role}-tokens", (role,), ["ingress"], ["liveliness_token"], _keys(suffixes))
    for role, suffixes in COMMAND_QUERIES.items():
        allow(f"{role}-commands", (role,), ["ingress"], ["query"], _keys(suffixes))
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": role, "cert_common_names": [role]} for role in ROLES],
        "policies": policies,
    }


def rules_table() -> str:
    """The rules as docs/security.md's table (markdown), one row per role that may do
    anything but listen and read; `tests/test_security.py` holds the page to it."""
    def cell(keys: tuple[str, ...]) -> str:
        return ", ".join(f"`{key}`" for key in keys) or "-"

    rows = ["| role | may publish | may answer | liveliness tokens | may ask besides the read-only queries |",
            "|---|---|---|---|---|"]
    for role in ROLES:
        if role == "router":
            continue  # the rules' holder: it listens, and relays what the rules let through
        rows.append(f"| {role} | {cell(PUBLISH.get(role, ()))} | {cell(SERVE.get(role, ()))} | "
                    f"{cell(TOKENS.get(role, ()))} | {cell(COMMAND_QUERIES.get(role, ()))} |")
    return "\n".join(rows)
