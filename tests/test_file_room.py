"""The Rerun recorder's repair of a cut .rrd (services/nodes/recorder/file_room.py), on
real files written by the Rerun SDK and read back by the `rerun` CLI."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from services.nodes.recorder.file_room import repair_in_place, verifies

pytestmark = pytest.mark.integration  # the rerun CLI in processes of its own, ~2 s each

ROWS_PER_CHUNK = 30  # as the recorder sends its columns: many small chunks


def write_recording(path: Path, chunks: int) -> None:
    rec = rr.RecordingStream("wheelmesh", recording_id="cut-test")
    rec.set_sinks(rr.FileSink(str(path)))
    for chunk in range(chunks):
        stamps = np.arange(chunk * ROWS_PER_CHUNK, (chunk + 1) * ROWS_PER_CHUNK) * 16_666_667
        times = [rr.TimeColumn("sim_time", duration=stamps.astype("timedelta64[ns]"))]
        rec.send_columns("robot/error", indexes=times, columns=rr.Scalars.columns(scalars=np.linspace(0, 1, 30)))
        rec.send_columns("robot/pose", indexes=times, columns=rr.Points3D.columns(positions=np.zeros((30, 3))))
    rec.disconnect()


def rows_of(path: Path, entity: str) -> int:
    """The rows of `entity` that `rerun rrd print` reads in `path`."""
    printed = subprocess.run([sys.executable, "-m", "rerun", "rrd", "print", "--verbose", str(path)],
                             capture_output=True, text=True, timeout=120, check=True).stdout
    return printed.count(entity)


def test_a_cut_recording_is_repaired_in_its_own_room_keeping_its_whole_chunks(tmp_path: Path):
    """The recorder writes many small chunks, which `rerun rrd merge` rewrites one per
    message, larger than the cut file (then the repair had nothing that fitted and left an
    empty recording); compacted, what was whole fits in the room the cut file holds."""
    whole = tmp_path / "whole.rrd"
    write_recording(whole, chunks=200)
    data = whole.read_bytes()
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(data[:len(data) * 6 // 10])
    assert not verifies(cut)
    size = repair_in_place(cut, "cut-test")
    assert size is not None and size == cut.stat().st_size <= len(data) * 6 // 10
    assert verifies(cut)
    assert rows_of(cut, "robot/error") > 0

