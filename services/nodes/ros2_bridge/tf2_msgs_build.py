"""`wheelmesh ros2 --build-tf2-msgs`: tf2_msgs/TFMessage's type support, built from its
interface (tf2_msgs/, our own copy of the one-line definition) with ROS 2's own
generators from the `ros2-build` extra, and installed into this environment, since no
wheel of tf2_msgs exists. It takes about 10 s on 2 cores; its type hash is upstream's
(RIHS01_e369d0f0...), so ROS 2 tools take its `/tf` as theirs.

Needs cmake, ninja and a C/C++ compiler on PATH (Debian: `apt-get install cmake
ninja-build g++`) and Python's headers; says in one line what is missing.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path

SOURCE = Path(__file__).with_name("tf2_msgs")
TOOLS = ("cmake", "ninja", "c++")
BUILD_TIMEOUT_S = 600


class BuildFailed(RuntimeError):
    """What stopped the build, in one line."""


def build_tf2_msgs(prefix: Path = Path(sys.prefix)) -> str:
    """Build and install tf2_msgs into `prefix` (this venv); a line saying what was done."""
    missing = [tool for tool in TOOLS if shutil.which(tool) is None]
    if missing:
        raise BuildFailed(f"building tf2_msgs needs {', '.join(missing)} "
                          "(Debian: apt-get install cmake ninja-build g++)")
    bin_dir = Path(sys.executable).parent
    env = {**os.environ, "AMENT_PREFIX_PATH": str(prefix), "PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}"}
    with tempfile.TemporaryDirectory(prefix="wheelmesh-tf2-msgs-") as build:
        steps = (
            ["cmake", "-S", str(SOURCE), "-B", build, "-G", "Ninja", f"-DCMAKE_PREFIX_PATH={prefix}",
             f"-DCMAKE_INSTALL_PREFIX={prefix}", f"-DPython3_EXECUTABLE={sys.executable}", "-DBUILD_TESTING=OFF"],
            ["cmake", "--build", build],
            ["cmake", "--install", build],
        )
        for step in steps:
            done = subprocess.run(step, env=env, capture_output=True, text=True, timeout=BUILD_TIMEOUT_S)
            if done.returncode != 0:
                lines = [line for line in (done.stdout + done.stderr).splitlines() if line.strip()]
                hint = "; is the ros2-build extra installed (uv sync --extra ros2 --extra ros2-build)?"
                raise BuildFailed(f"tf2_msgs: `{' '.join(step[:2])}` failed: {lines[-1] if lines else '?'}{hint}")
    _untracked_by_uv(prefix)
    return f"built tf2_msgs (TFMessage) into {prefix}: the bridge publishes /tf"


def _untracked_by_uv(prefix: Path) -> None:
    """Remove the egg-info the install wrote: uv takes it for a package the lock does not
    name, and an exact `uv sync --extra ros2` would then delete tf2_msgs again (the build
    is nobody's package; its files stay until the venv goes)."""
    site = Path(sysconfig.get_paths(vars={"base": str(prefix), "platbase": str(prefix)})["purelib"])
    for egg_info in site.glob("tf2_msgs-*.egg-info"):
        shutil.rmtree(egg_info)
