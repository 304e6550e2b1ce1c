"""Room for the recording: a full disk stops the .rrd file in one line and leaves it readable.

The SDK writes the file on a thread of its own and cannot tell us of a full disk (it logs,
drops the rest and leaves a file cut mid-message, which `rerun rrd verify` refuses). So the
recorder watches the room left (`DiskGuard`) and closes the file while its footer fits;
when someone else filled the disk first and a write failed, `repair_in_place` rewrites the
file with what Rerun's own `rerun rrd` reads of it: every whole message, and a footer.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import rerun as rr

REPAIR_TIMEOUT_S = 120.0


class DiskGuard:
    """Says when the recording must stop: less room than twice the largest growth between
    two looks, plus the footer."""

    RESERVE_BYTES = 64 * 1024  # the footer and the data in flight

    def __init__(self, path: Path):
        self.path = path
        self.size = 0
        self.largest_growth = 0

    def running_out(self) -> str | None:
        """Why the file must stop now ("disk full: ..."), or None."""
        try:
            size = self.path.stat().st_size
            free = shutil.disk_usage(self.path.parent).free
        except OSError:
            return None
        self.largest_growth = max(self.largest_growth, size - self.size)
        self.size = size
        if free < self.RESERVE_BYTES + 2 * self.largest_growth:
            return f"disk full: {free // 1024} kB left beside {self.path.name}"
        return None


    @staticmethod
    def full(path: Path) -> bool:
        """No room left beside `path` for more than a few blocks."""
        try:
            return shutil.disk_usage(path.parent).free < DiskGuard.RESERVE_BYTES
        except OSError:
            return True


def verifies(path: Path) -> bool:
    """`rerun rrd verify` passes: the file is whole, footer included."""
    try:
        return subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(path)], capture_output=True,
                              timeout=REPAIR_TIMEOUT_S, stdin=subprocess.DEVNULL).returncode == 0
    except subprocess.TimeoutExpired:
        return False


def repair_in_place(path: Path, recording_id: str) -> int | None:
    """Rewrite a cut .rrd with what Rerun reads of it, in no more bytes than it holds (so
    it fits where it is); its new size, or None if nothing of it was whole (the disk was
    full before its first message) or no rewrite fits: then it is left an empty recording
    of `recording_id` that verifies."""
    readable = _readable_copy(path, path.stat().st_size)
    if readable is None:
        path.write_bytes(b"")  # the room it held, for the empty recording's header and footer
        empty = rr.RecordingStream("wheelmesh", recording_id=recording_id)
        empty.set_sinks(rr.FileSink(str(path)))
        empty.disconnect()
        return None
    with path.open("r+b") as stream:  # over its own blocks: no new room needed
        stream.write(readable)
        stream.truncate()
    return len(readable)


def _readable_copy(path: Path, room: int) -> bytes | None:
    """Every whole message of a cut .rrd, with a footer, in at most `room` bytes: compacted
    first (`rerun rrd optimize` joins the recorder's many small chunks: 141 kB out of a
    393 kB cut file, measured), else as they are (`rerun rrd merge`: a chunk per message,
    which measured larger than the cut file it came from: 405 kB out of 393)."""
    for command in ("optimize", "merge"):
        copy = subprocess.run([sys.executable, "-m", "rerun", "rrd", command, str(path)], capture_output=True,
                              timeout=REPAIR_TIMEOUT_S, stdin=subprocess.DEVNULL)
        if copy.returncode == 0 and copy.stdout and len(copy.stdout) <= room:
            return copy.stdout
    return None
