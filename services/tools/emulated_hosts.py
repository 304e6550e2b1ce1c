"""Several hosts on one machine (as root): a network namespace per host, each joined by a
veth pair to a "wan" namespace that routes between them through a userspace delay line
(services/tools/delay_line.py; this kernel has no `tc netem`).

Host i has the address 10.<net>.<i>.2; every packet from one host to another crosses the
delay line once, so `delay_ms` is the one-way delay. Settings change mid-run
(`set_link`): delay, loss, a silent cut of a host (packets dropped, links up), a one-way
cut, or two hosts that reach the others but not each other (`block`).

    with EmulatedHosts(["a", "b", "c"], workdir) as hosts:
        sim = hosts.start("a", ["sim", "--listen", f"tcp/{hosts.address('a')}:7447"], log)
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterable
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
TUN_DEVICE = "wmtun"
TUN_TABLE = "100"
_instances = itertools.count()


def unavailable_reason() -> str | None:
    """Why hosts cannot be emulated here (None if they can)."""
    if os.geteuid() != 0:
        return "emulated hosts need root (network namespaces)"
    if shutil.which("ip") is None:
        return "emulated hosts need iproute2's `ip`"
    if not os.path.exists("/dev/net/tun"):
        return "emulated hosts need /dev/net/tun"
    return None


def _ip(*args: str) -> None:
    done = subprocess.run(["ip", *args], capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {done.stderr.strip()}")


class EmulatedHosts:
    def __init__(self, names: Iterable[str], workdir: Path):
        self.names = list(names)
        self.workdir = Path(workdir)
        number = next(_instances)
        self.tag = f"wm{os.getpid() % 10000}x{number}"
        self.net = 100 + (os.getpid() + number) % 100
        self.wan = f"{self.tag}wan"
        self.settings_path = self.workdir / "link.json"
        self.delay_line: subprocess.Popen | None = None
        self.processes: list[subprocess.Popen] = []

    def namespace(self, name: str) -> str:
        return f"{self.tag}{name}"

    def address(self, name: str) -> str:
        return f"10.{self.net}.{self.names.index(name) + 1}.2"

    # -- set-up and tear-down ------------------------------------------------------------

    def __enter__(self) -> EmulatedHosts:
        try:
            self._create()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def _create(self) -> None:
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.set_link()
        _ip("netns", "add", self.wan)
        wan = ["ip", "netns", "exec", self.wan]
        for setting in ("net.ipv4.ip_forward=1", "net.ipv4.conf.all.rp_filter=0", "net.ipv4.conf.default.rp_filter=0"):
            subprocess.run([*wan, "sysctl", "-qw", setting], check=True)
        _ip("-n", self.wan, "link", "set", "lo", "up")
        for index, name in enumerate(self.names, start=1):
            namespace, outside, inside = self.namespace(name), f"{self.tag}{index}w", f"{self.tag}{index}h"
            _ip("netns", "add", namespace)
            _ip("link", "add", outside, "netns", self.wan, "type", "veth", "peer", "name", inside, "netns", namespace)
            _ip("-n", self.wan, "addr", "add", f"10.{self.net}.{index}.1/24", "dev", outside)
            _ip("-n", self.wan, "link", "set", outside, "up")
            _ip("-n", namespace, "addr", "add", f"{self.address(name)}/24", "dev", inside)
            _ip("-n", namespace, "link", "set", inside, "up")
            _ip("-n", namespace, "link", "set", "lo", "up")
            _ip("-n", namespace, "route", "add", "default", "via", f"10.{self.net}.{index}.1")
            # What comes in from a host goes through the delay line; what the line writes
            # back (in from the TUN device) is routed by the main table to its host.
            _ip("-n", self.wan, "rule", "add", "iif", outside, "lookup", TUN_TABLE)
        ready = self.workdir / "delay-line.ready"
        ready.unlink(missing_ok=True)  # a stale one (a workdir used before) would be taken for this line's
        self.delay_line = subprocess.Popen(
            [*wan, sys.executable, "-m", "services.tools.delay_line", "--device", TUN_DEVICE,
             "--settings", str(self.settings_path), "--ready", str(ready)],
            cwd=REPO, stdout=(self.workdir / "delay-line.log").open("wb"), stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL)
        deadline = time.monotonic() + 10
        while not ready.exists():
            if self.delay_line.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the delay line did not start: {(self.workdir / 'delay-line.log').read_text()}")
            time.sleep(0.02)
        _ip("-n", self.wan, "link", "set", TUN_DEVICE, "up")
        subprocess.run([*wan, "sysctl", "-qw", f"net.ipv4.conf.{TUN_DEVICE}.rp_filter=0"], check=True)
        _ip("-n", self.wan, "route", "add", "default", "dev", TUN_DEVICE, "table", TUN_TABLE)

    def close(self) -> None:
        for process in self.processes:
            if process.poll() is None:
                process.kill()
        if self.delay_line is not None and self.delay_line.poll() is None:
            self.delay_line.terminate()
            self.delay_line.wait(timeout=10)
        for namespace in [self.wan, *map(self.namespace, self.names)]:
            subprocess.run(["ip", "netns", "del", namespace], capture_output=True)

    # -- the link ------------------------------------------------------------------------

    def set_link(self, *, delay_ms: float = 0.0, loss: float = 0.0, cut: Iterable[str] = (),
                 cut_from: Iterable[str] = (), block: Iterable[tuple[str, str]] = ()) -> None:
        """The delay line's settings from now on, hosts by name (taken within 50 ms)."""
        settings = {"delay_ms": delay_ms, "loss": loss, "cut": [self.address(n) for n in cut],
                    "cut_from": [self.address(n) for n in cut_from],
                    "block": [[self.address(a), self.address(b)] for a, b in block]}
        partial = self.settings_path.with_suffix(".tmp")
        partial.write_text(json.dumps(settings))
        partial.replace(self.settings_path)

    # -- processes -----------------------------------------------------------------------

    def start(self, host: str, argv: list[str], log: Path, *, env: dict[str, str] | None = None) -> subprocess.Popen:
        """`wheelmesh <argv>` on `host`, its output in `log`, in a session of its own."""
        return self.run(host, [sys.executable, "-m", "services.cli", *argv], log, env=env)

    def run(self, host: str, command: list[str], log: Path, *, env: dict[str, str] | None = None) -> subprocess.Popen:
        process = subprocess.Popen(["ip", "netns", "exec", self.namespace(host), *command], cwd=REPO,
                                   stdout=log.open("wb"), stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                   start_new_session=True, env=env)
        self.processes.append(process)
        return process
