"""Reading the recorder's .rrd files back: with rerun.chunk, and with `rerun rrd verify`."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pyarrow
import rerun.chunk as rc


def verify(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(path)],
                          capture_output=True, text=True, timeout=120)


def stamps_of(path: Path, entity: str, timeline: str = "sim_time") -> list[int]:
    """The sim_time (or another timeline's value) of every temporal row of `entity` (a file
    without its footer reads too)."""
    stamps = []
    for chunk in rc.RrdReader(path).stream():
        if chunk.entity_path == entity and not chunk.is_static:
            stamps += chunk.to_record_batch().column(timeline).cast(pyarrow.int64()).to_pylist()
    return stamps


def last_text(path: Path, entity: str) -> str | None:
    """The text of the last TextDocument logged at `entity`."""
    text = None
    for chunk in rc.RrdReader(path).stream():
        if chunk.entity_path == entity:
            column = chunk.to_record_batch().column("TextDocument:text").to_pylist()
            text = column[-1][0] if column and column[-1] else text
    return text
