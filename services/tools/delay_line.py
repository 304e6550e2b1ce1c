"""A userspace delay line on a TUN device: the netem this kernel lacks, for emulated hosts.

Run inside the "wan" namespace of `services/tools/emulated_hosts.py`, where policy routing
sends every packet between hosts into the TUN device. Each packet read is dropped (loss,
or a cut) or written back after its delay; the kernel then routes it on to its host.
Packets wait on a heap by due time, so one direction is never reordered (same delay).

The settings are a JSON file, read again whenever it changes, so a test can cut a host
mid-run (links stay up: a silent cut, as a Wi-Fi drop):

    {"delay_ms": 5, "loss": 0.01, "cut": ["10.0.2.2"], "cut_from": [], "block": [["a", "b"]]}

`cut` drops every packet to or from an address, `cut_from` only those it sends (a one-way
cut), `block` the packets from the first address of a pair to the second.

    python -m services.tools.delay_line --device wmtun --settings FILE
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import heapq
import json
import os
import random
import select
import signal
import struct
import sys
import time
from dataclasses import dataclass, field

TUNSETIFF = 0x400454CA
IFF_TUN, IFF_NO_PI = 0x0001, 0x1000
SETTINGS_POLL_S = 0.05


@dataclass
class LineSettings:
    delay_ms: float = 0.0
    loss: float = 0.0
    cut: frozenset[bytes] = frozenset()
    cut_from: frozenset[bytes] = frozenset()
    block: frozenset[tuple[bytes, bytes]] = frozenset()

    @classmethod
    def from_json(cls, data: dict) -> LineSettings:
        def address(text: str) -> bytes:
            return bytes(int(part) for part in text.split("."))

        return cls(delay_ms=float(data.get("delay_ms", 0.0)), loss=float(data.get("loss", 0.0)),
                   cut=frozenset(map(address, data.get("cut", []))),
                   cut_from=frozenset(map(address, data.get("cut_from", []))),
                   block=frozenset((address(a), address(b)) for a, b in data.get("block", [])))

    def passes(self, source: bytes, destination: bytes, draw: float) -> bool:
        if source in self.cut or destination in self.cut or source in self.cut_from:
            return False
        if (source, destination) in self.block:
            return False
        return draw >= self.loss


@dataclass
class DelayLine:
    fd: int
    settings_path: str
    settings: LineSettings = field(default_factory=LineSettings)
    seed: int = 0
    settings_mtime: float = -1.0

    def reload(self) -> None:
        try:
            mtime = os.stat(self.settings_path).st_mtime_ns
        except FileNotFoundError:
            return
        if mtime == self.settings_mtime:
            return
        try:
            with open(self.settings_path) as file:
                self.settings = LineSettings.from_json(json.load(file))
        except (OSError, ValueError) as exc:  # a file being rewritten: keep the last settings
            print(f"delay line: settings not read ({exc})", file=sys.stderr, flush=True)
            return
        self.settings_mtime = mtime

    def run(self, stop: list[bool]) -> None:
        draws = random.Random(self.seed)
        waiting: list[tuple[float, int, bytes]] = []
        order = 0
        next_reload = 0.0
        while not stop[0]:
            now = time.monotonic()
            if now >= next_reload:
                self.reload()
                next_reload = now + SETTINGS_POLL_S
            while waiting and waiting[0][0] <= now:
                with contextlib.suppress(BlockingIOError):  # the kernel's queue is full: a loss
                    os.write(self.fd, heapq.heappop(waiting)[2])
            wait = min(SETTINGS_POLL_S, waiting[0][0] - now if waiting else SETTINGS_POLL_S)
            readable, _, _ = select.select([self.fd], [], [], max(wait, 0.0))
            if not readable:
                continue
            for _ in range(64):  # drain what is there, then release what is due
                try:
                    packet = os.read(self.fd, 65536)
                except BlockingIOError:
                    break
                if len(packet) < 20 or packet[0] >> 4 != 4:
                    continue  # IPv4 only: the hosts have no IPv6 addresses
                if not self.settings.passes(packet[12:16], packet[16:20], draws.random()):
                    continue
                order += 1
                heapq.heappush(waiting, (time.monotonic() + self.settings.delay_ms / 1000.0, order, packet))


def open_tun(name: str) -> int:
    fd = os.open("/dev/net/tun", os.O_RDWR | os.O_NONBLOCK)
    fcntl.ioctl(fd, TUNSETIFF, struct.pack("16sH", name.encode(), IFF_TUN | IFF_NO_PI))
    return fd


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", required=True)
    parser.add_argument("--settings", required=True)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--ready", help="a file written once the device is open")
    args = parser.parse_args(argv)
    stop = [False]
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.__setitem__(0, True))
    fd = open_tun(args.device)
    if args.ready:
        with open(args.ready, "w") as file:
            file.write(str(os.getpid()))
    DelayLine(fd, args.settings, seed=args.seed).run(stop)
    return 0


if __name__ == "__main__":
    sys.exit(main())
