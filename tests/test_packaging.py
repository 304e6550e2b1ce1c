"""The documented sequences of `uv sync` with the ROS 2 extras leave a working environment.

The ROS wheels each carry their colcon build's egg-info beside their dist-info; uv takes
it for a package the lock does not name, and an exact sync removes it with its top-level
package, the wheel's own files (pyproject.toml's `reinstall-package` says more). Each
sequence runs in an environment of its own (UV_PROJECT_ENVIRONMENT), on a copy of the
project, from uv's cache as a user's second sync would.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

from tests.conftest import REPO

pytestmark = pytest.mark.integration
ROS_IMPORTS = "import rclpy, std_msgs.msg, nav_msgs.msg, tf2_msgs.msg, services.nodes.ros2_bridge.ros_side"
SOURCES = ("pyproject.toml", "uv.lock", "README.md", "services", "shared")


@pytest.fixture
def project(tmp_path: Path) -> tuple[Path, dict[str, str]]:
    if shutil.which("uv") is None:
        pytest.skip("uv is not on PATH")
    copy = tmp_path / "wheelmesh"
    for name in SOURCES:
        source = REPO / name
        if source.is_dir():
            shutil.copytree(source, copy / name, ignore=shutil.ignore_patterns("__pycache__"))
        else:
            copy.mkdir(exist_ok=True)
            shutil.copy2(source, copy / name)
    env = {key: value for key, value in os.environ.items() if key not in ("VIRTUAL_ENV", "PYTHONPATH")}
    env["UV_PROJECT_ENVIRONMENT"] = str(tmp_path / "venv")
    return copy, env


def uv(project: tuple[Path, dict[str, str]], *args: str) -> subprocess.CompletedProcess:
    where, env = project
    done = subprocess.run(["uv", *args], cwd=where, env=env, capture_output=True, text=True, timeout=600,
                          stdin=subprocess.DEVNULL)
    assert done.returncode == 0, f"uv {' '.join(args)}: {done.stderr[-2000:]}"
    return done


def imports(project: tuple[Path, dict[str, str]], statement: str) -> subprocess.CompletedProcess:
    where, env = project
    return subprocess.run(["uv", "run", "--no-sync", "python", "-c", statement], cwd=where, env=env,
                          capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)


def test_the_readme_set_up_then_an_exact_sync_of_the_ros2_extra_keeps_rclpy_and_tf2_msgs(project):
    """The README's ROS 2 set-up (both extras, tf2_msgs built), then what a user types
    next: `uv sync --extra ros2`, which removes the build extra's packages."""
    uv(project, "sync", "--inexact", "--extra", "ros2", "--extra", "ros2-build")
    built = uv(project, "run", "--no-sync", "wheelmesh", "ros2", "--build-tf2-msgs")
    assert "built tf2_msgs" in built.stdout + built.stderr
    uv(project, "sync", "--extra", "ros2")
    found = imports(project, ROS_IMPORTS)
    assert found.returncode == 0, found.stderr[-2000:]
    removed = imports(project, "import catkin_pkg")  # the build extra's: gone, as asked
    assert removed.returncode != 0


def test_the_same_exact_sync_twice_then_uv_run_keep_rclpy_and_a_plain_sync_removes_ros_whole(project):
    uv(project, "sync", "--extra", "ros2")
    uv(project, "sync", "--extra", "ros2")
    uv(project, "run", "python", "-c", "pass")  # an inexact sync of the project alone
    found = imports(project, "import rclpy, std_msgs.msg, geometry_msgs.msg, services.nodes.ros2_bridge.service")
    assert found.returncode == 0, found.stderr[-2000:]
    # Back to the project without ROS: nothing of it stays importable half-removed, and the
    # bridge says how to install it.
    uv(project, "sync")
    gone = imports(project, "import rclpy")
    assert "No module named 'rclpy'" in gone.stderr, gone.stderr[-2000:]
    where, env = project
    bridge = subprocess.run(["uv", "run", "--no-sync", "wheelmesh", "ros2"], cwd=where, env=env, capture_output=True,
                            text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert bridge.returncode == 2 and "needs the ros2 extra" in bridge.stderr, bridge.stderr[-2000:]
