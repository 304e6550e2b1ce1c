"""A Docker engine of the test's own, for running docker-compose.yml for real.

It installs Debian's docker.io, docker-compose and debootstrap when they are missing (as
root; the README says so), starts a daemon with its own socket, data root and pid file
(see `storage_driver`), and stops it and removes its data however
the test ended. When no image registry can provide the Dockerfile's base image, it builds
a stand-in from Debian's packages (debootstrap) and tags it with that name: a fixture of
the test, not a change to the Dockerfile a user with a registry builds.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

PACKAGES = {"dockerd": "docker.io", "docker-compose": "docker-compose", "debootstrap": "debootstrap"}
DEBIAN_MIRROR = "http://deb.debian.org/debian"
CA_BUNDLE = Path(os.environ.get("SSL_CERT_FILE", "/etc/ssl/certs/ca-certificates.crt"))


class DockerEngine:
    def __init__(self, root: Path):
        self.root = root
        self.socket = root / "docker.sock"
        self.env = {**os.environ, "DOCKER_HOST": f"unix://{self.socket}"}

    def run(self, *args: str, timeout: float = 600, cwd: Path | None = None,
            env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
        return subprocess.run(args, cwd=cwd, env={**self.env, **(env or {})}, capture_output=True, text=True,
                              timeout=timeout, stdin=subprocess.DEVNULL)

    def ensure_image(self, dockerfile: Path) -> str:
        """The Dockerfile's base image: pulled, or else built from Debian's packages."""
        base = re.search(r"^FROM\s+(\S+)", dockerfile.read_text(), re.MULTILINE).group(1)
        if self.run("docker", "image", "inspect", base).returncode == 0:
            return "present"
        if self.run("docker", "pull", base, timeout=120).returncode == 0:
            return "pulled"
        rootfs = self.root / "rootfs"
        _check(subprocess.run(["debootstrap", "--variant=minbase", "--include=python3,python3-pip,python3-venv,"
                               "ca-certificates", "bookworm", str(rootfs), DEBIAN_MIRROR],
                              capture_output=True, text=True, timeout=900), "debootstrap")
        # As in the official python image: pip may install system-wide, `python` exists.
        (rootfs / "usr/lib/python3.11/EXTERNALLY-MANAGED").unlink(missing_ok=True)
        (rootfs / "usr/bin/python").symlink_to("python3")
        # Package downloads from inside may pass a proxy whose CA only the host's bundle has.
        shutil.copyfile(CA_BUNDLE, rootfs / "etc/ssl/certs/ca-certificates.crt")
        bundle = "/etc/ssl/certs/ca-certificates.crt"
        tar = subprocess.Popen(["tar", "-C", str(rootfs), "-c", "."], stdout=subprocess.PIPE)
        imported = subprocess.run(
            ["docker", "import", "--change", f"ENV SSL_CERT_FILE={bundle} PIP_CERT={bundle} "
             f"REQUESTS_CA_BUNDLE={bundle} PATH=/usr/local/bin:/usr/bin:/bin", "-", base],
            stdin=tar.stdout, env=self.env, capture_output=True, text=True, timeout=600)
        tar.wait()
        _check(imported, "docker import")
        shutil.rmtree(rootfs, ignore_errors=True)
        return "built from Debian packages"


def _check(result: subprocess.CompletedProcess, what: str) -> None:
    if result.returncode != 0:
        raise RuntimeError(f"{what} failed ({result.returncode}): {(result.stderr or result.stdout)[-2000:]}")


def install_missing() -> None:
    missing = [package for program, package in PACKAGES.items() if shutil.which(program) is None]
    if not missing:
        return
    if os.geteuid() != 0:
        pytest.skip(f"the compose test needs {', '.join(missing)} (apt-get install {' '.join(missing)}, as root)")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    _check(subprocess.run(["apt-get", "update", "-qq"], env=env, capture_output=True, text=True, timeout=600),
           "apt-get update")
    _check(subprocess.run(["apt-get", "install", "-y", "-qq", *missing], env=env, capture_output=True, text=True,
                          timeout=900), "apt-get install")


def storage_driver() -> str:
    """overlay2 where the kernel has overlayfs, else vfs. Measured here for the one-lap
    test: vfs copies every layer into every container (23 GB of disk, about 2 min to
    build and create), overlay2 shares them (1.4 GB, 30 s)."""
    return "overlay2" if "overlay" in Path("/proc/filesystems").read_text() else "vfs"


@contextmanager
def docker_engine(root: Path, *, namespace: str | None = None, keep_data: bool = False) -> Iterator[DockerEngine]:
    """A daemon whose images and containers live under `root` (removed at the end unless
    `keep_data`: a later daemon on the same root finds the images built), in the network
    namespace `namespace` if given (an emulated host: its containers' traffic leaves by it)."""
    install_missing()
    root.mkdir(parents=True, exist_ok=True)
    engine = DockerEngine(root)
    log = (root / "dockerd.log").open("ab")
    # nsenter, not `ip netns exec`: that remounts /sys, hiding the cgroups the daemon needs.
    in_namespace = ["nsenter", f"--net=/run/netns/{namespace}"] if namespace else []
    daemon = subprocess.Popen(
        [*in_namespace, "dockerd", "--data-root", str(root / "data"), "--exec-root", str(root / "exec"),
         "--pidfile", str(root / "docker.pid"), "--host", f"unix://{engine.socket}", "--storage-driver",
         storage_driver()],
        stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 60
        while engine.run("docker", "info", timeout=30).returncode != 0:
            if daemon.poll() is not None or time.monotonic() > deadline:
                last = (root / "dockerd.log").read_text().strip().splitlines()[-1:]
                pytest.skip(f"a Docker engine cannot run here: {last}")
            time.sleep(0.5)
        yield engine
    finally:
        daemon.send_signal(signal.SIGTERM)
        try:
            daemon.wait(timeout=60)
        except subprocess.TimeoutExpired:
            daemon.kill()
            daemon.wait()
        log.close()
        if not keep_data:
            shutil.rmtree(root / "data", ignore_errors=True)
