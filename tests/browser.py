"""A headless Chromium driven over the DevTools protocol on a pipe (`--remote-debugging-pipe`:
commands on its fd 3, answers on its fd 4, JSON each ended by a NUL), so that a test can
screenshot a page that takes real time to come up (Rerun's web viewer compiles its WASM
first) with nothing beyond the standard library. WebGL runs on SwiftShader, Chromium's
software renderer."""

from __future__ import annotations

import base64
import ctypes
import fcntl
import json
import os
import select
import shutil
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

CHROMIUM = "/usr/lib/chromium/chromium"  # Debian's binary (its /usr/bin/chromium is a shell wrapper)
ANSWER_TIMEOUT_S = 180.0  # a screenshot waits for the page's main thread (a WASM compile, under load)
CLONE_NEWNET = 0x40000000


def enter_network_namespace(name: str) -> None:
    """This process into the network namespace `ip netns` calls `name` (os.setns is 3.12+)."""
    libc = ctypes.CDLL(None, use_errno=True)
    fd = os.open(f"/run/netns/{name}", os.O_RDONLY)
    try:
        if libc.setns(fd, CLONE_NEWNET) != 0:
            raise OSError(ctypes.get_errno(), f"setns {name}")
    finally:
        os.close(fd)


def chromium_binary() -> str | None:
    if Path(CHROMIUM).exists():
        return CHROMIUM
    return shutil.which("chromium") or shutil.which("chromium-browser")


class HeadlessPage:
    """One page of a headless Chromium at `url`, `window` CSS pixels (one device pixel each),
    until `close()`."""

    def __init__(self, url: str, window: tuple[int, int], *, netns: str | None = None):
        """`netns`: in that network namespace (entered in the child: `ip netns exec` would
        take the protocol's fds)."""
        binary = chromium_binary()
        if binary is None:
            raise FileNotFoundError("no chromium")
        commands_read, self._commands = os.pipe()
        self._answers, answers_write = os.pipe()
        # Above 4 in the parent, so that moving them to 3 and 4 in the child clobbers neither.
        child_ends = [fcntl.fcntl(end, fcntl.F_DUPFD, 10) for end in (commands_read, answers_write)]
        for end in (commands_read, answers_write):
            os.close(end)

        def give_pipes() -> None:  # in the child, before the fds not passed are closed
            if netns is not None:
                enter_network_namespace(netns)
            os.dup2(child_ends[0], 3)
            os.dup2(child_ends[1], 4)

        self.process = subprocess.Popen(
            [binary, "--headless=new", "--no-sandbox", "--remote-debugging-pipe",
             "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--no-first-run", "--mute-audio",
             f"--window-size={window[0]},{window[1]}", url],
            pass_fds=(3, 4), preexec_fn=give_pipes, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL, start_new_session=True)
        for end in child_ends:
            os.close(end)
        self._buffer = b""
        self._next_id = 0
        targets = self._call("Target.getTargets")["targetInfos"]
        page = next(target for target in targets if target["type"] == "page")
        self._session = self._call("Target.attachToTarget", targetId=page["targetId"], flatten=True)["sessionId"]
        # The page's own size (the window's holds a headless browser's frame too).
        self._call("Emulation.setDeviceMetricsOverride", width=window[0], height=window[1], deviceScaleFactor=1,
                   mobile=False)

    def _call(self, method: str, **params) -> dict:
        self._next_id += 1
        message = {"id": self._next_id, "method": method, "params": params}
        if method != "Target.getTargets" and method != "Target.attachToTarget":
            message["sessionId"] = self._session
        os.write(self._commands, json.dumps(message).encode() + b"\0")
        while True:
            while b"\0" not in self._buffer:
                # Its helper processes hold the pipe too: a browser that died leaves it open.
                if not select.select([self._answers], [], [], ANSWER_TIMEOUT_S)[0]:
                    raise TimeoutError(f"chromium ({self.process.poll()}) did not answer {method} within "
                                       f"{ANSWER_TIMEOUT_S:g} s")
                chunk = os.read(self._answers, 1 << 20)
                if not chunk:
                    raise RuntimeError(f"chromium exited ({self.process.poll()}) before answering {method}")
                self._buffer += chunk
            raw, self._buffer = self._buffer.split(b"\0", 1)
            answer = json.loads(raw)
            if answer.get("id") == self._next_id:
                if "error" in answer:
                    raise RuntimeError(f"{method}: {answer['error']}")
                return answer["result"]

    def screenshot(self, path: Path) -> None:
        path.write_bytes(base64.b64decode(self._call("Page.captureScreenshot", format="png")["data"]))

    def screenshot_when(self, path: Path, shows: Callable[[Path], bool], timeout: float) -> bool:
        """Screenshots every second into `path` until `shows(path)` or `timeout` (False)."""
        deadline = time.monotonic() + timeout
        while True:
            self.screenshot(path)
            if shows(path):
                return True
            if time.monotonic() > deadline:
                return False
            time.sleep(1.0)

    def close(self) -> None:
        os.close(self._commands)
        os.close(self._answers)
        self.process.terminate()
        try:
            self.process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
