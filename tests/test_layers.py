"""The layering rule, read from the imports of every module (also those inside functions):

- `shared.core` (pure math) imports nothing of the project but `shared.core`;
- `shared.contract` (the wire contract) imports only `shared.core` and itself;
- `shared.mesh` (the Zenoh side) imports only `shared`;
- a node (`services.nodes.<name>`) imports only `shared` and its own package, never
  another node;
- a tool (`services.tools.*`) imports only `shared` and other tool modules, and reaches
  nodes only by starting them as processes; no command module imports another command
  (commands share procedures through modules that are not commands);
- `services.cli` imports only `shared` (it loads commands by name).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from services.cli import COMMANDS

from conftest import REPO

PROJECT = ("shared", "services")
COMMAND_MODULES = {module for module, _summary in COMMANDS.values()}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def project_imports(path: Path) -> list[tuple[int, str]]:
    """(line, imported module) for every import of the project's own modules."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names = [node.module]
        else:
            continue
        found += [(node.lineno, name) for name in names if name.split(".")[0] in PROJECT]
    return found


def within(name: str, package: str) -> bool:
    return name == package or name.startswith(package + ".")


def node_of(name: str) -> str | None:
    parts = name.split(".")
    return ".".join(parts[:3]) if len(parts) >= 3 and parts[:2] == ["services", "nodes"] else None


def layer_of(name: str) -> str | None:
    for layer in ("shared.core", "shared.contract", "shared.mesh", "services.nodes", "services.tools"):
        if within(name, layer):
            return layer
    return name if name in ("shared", "services", "services.cli") else None


def violation(importer: str, imported: str) -> str | None:
    """Why `importer` may not import `imported`, or None if it may."""
    layer = layer_of(importer)
    if layer == "shared.core":
        return None if within(imported, "shared.core") else "core imports only core"
    if layer == "shared.contract":
        ok = within(imported, "shared.core") or within(imported, "shared.contract")
        return None if ok else "contract imports only core and contract"
    if layer in ("shared", "shared.mesh"):
        return None if within(imported, "shared") else "shared never imports services"
    if layer == "services.cli":
        return None if within(imported, "shared") else "the cli loads commands by name, not by import"
    if layer == "services.nodes" and node_of(importer):
        if within(imported, "shared") or node_of(imported) == node_of(importer):
            return None
        return "a node imports only shared and its own package"
    if layer == "services.tools":
        if within(imported, "services.nodes"):
            return "a tool reaches nodes only by starting them as processes"
        # (A command that is a package imports its own modules: `from services.tools.bench import overhead`.)
        if importer in COMMAND_MODULES and imported in COMMAND_MODULES and imported != importer:
            return "a command imports no other command (share a procedure module instead)"
        return None if within(imported, "shared") or within(imported, "services.tools") else "tools import shared"
    return None if imported == importer else f"{importer}: package files import nothing of the project"


SOURCES = sorted(p for top in PROJECT for p in (REPO / top).rglob("*.py"))


def test_every_module_is_in_a_layer():
    assert len(SOURCES) > 30
    assert [module_name(p) for p in SOURCES if layer_of(module_name(p)) is None] == []


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(REPO)))
def test_imports_follow_the_layers(path: Path):
    importer = module_name(path)
    offending = [f"{path.relative_to(REPO)}:{line}: import {name} ({why})"
                 for line, name in project_imports(path) if (why := violation(importer, name))]
    assert not offending, "\n".join(offending)


@pytest.mark.parametrize(("importer", "imported", "rule"), [
    ("shared.core.kinematics", "shared.contract.messages", "core imports only core"),
    ("shared.contract.params", "shared.mesh.bus", "contract imports only core and contract"),
    ("shared.mesh.bus", "services.nodes.sim.physics", "shared never imports services"),
    ("services.nodes.controller", "services.nodes.odometry", "a node imports only shared and its own package"),
    ("services.tools.bench", "services.nodes.sim.physics", "a tool reaches nodes only by starting them"),
    ("services.tools.demo", "services.tools.calibrate", "a command imports no other command"),
])
def test_the_rule_names_each_kind_of_violation(importer, imported, rule):
    assert violation(importer, imported).startswith(rule)
    assert violation("services.nodes.sim.service", "services.nodes.sim.physics") is None
    assert violation("services.tools.demo", "services.tools.boxes_mission") is None


ROS_PACKAGES = {"rclpy", "std_msgs", "std_srvs", "geometry_msgs", "nav_msgs", "sensor_msgs", "rosgraph_msgs",
                "visualization_msgs", "tf2_msgs", "builtin_interfaces"}


def test_only_the_ros2_bridge_imports_ros():
    """The default install stays free of ROS: nothing outside services/nodes/ros2_bridge/
    imports rclpy or a ROS message package, and there only its ROS half (the command's
    module loads without ROS, to say how to install it)."""
    importers = set()
    for path in SOURCES:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = ([alias.name for alias in node.names] if isinstance(node, ast.Import) else
                     [node.module] if isinstance(node, ast.ImportFrom) and node.module else [])
            if any(name.split(".")[0] in ROS_PACKAGES for name in names):
                importers.add(str(path.relative_to(REPO)))
    assert importers == {"services/nodes/ros2_bridge/ros_side.py", "services/nodes/ros2_bridge/probe.py"}
