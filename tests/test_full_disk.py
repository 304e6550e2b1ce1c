"""Full disks and cut files: the writers on a tmpfs of a few hundred kB say "disk full" in
one line, keep what they wrote readable and the mesh goes on driving; readers of a cut
MCAP read it up to its last whole chunk and say how much."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from recordings import verify

from shared.contract.mcap_format import LogRead, read_log, topic_types

from conftest import REPO, LocalMesh, run_cli, wait_for

pytestmark = pytest.mark.integration


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A tmpfs of 2 MB (a one-lap recording pair needs about 4), mounted for the test (root only)."""
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("a tmpfs needs root and mount(8)")
    where = tmp_path / "small"
    where.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(where)], capture_output=True,
                             text=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.strip()}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def fill(path: Path, leave: int = 0) -> None:
    """Fill the disk of `path` up to `leave` bytes."""
    with path.open("wb", buffering=0) as stream:
        try:
            while shutil.disk_usage(path.parent).free > leave:
                stream.write(b"\0" * min(65536, max(4096, shutil.disk_usage(path.parent).free - leave)))
        except OSError:
            pass


def test_writers_on_a_full_disk_say_so_in_one_line_and_the_lap_completes(mesh: LocalMesh, small_disk: Path):
    mesh.start_sim()
    mesh.start("odometry")
    mesh.start("controller")
    markers = mesh.start("markers", "--file", str(small_disk / "markers.jsonl"))
    record = mesh.start("record", "--output", str(small_disk / "mission.mcap"))
    recorder = mesh.start("recorder", "--save", str(small_disk / "mission.rrd"), "--no-png")
    mesh.wait_until_answering("sim", "odometry", "controller", "markers", "record", "recorder")
    fill(small_disk / "filler", leave=1_200_000)  # the recordings fill the rest within the lap
    run_dir = mesh.tmp_path / "run"  # the mission's summary on a disk with room
    mission = run_cli("mission", "boxes", "--laps", "1", "--connect", mesh.endpoint, "--run-dir", str(run_dir))
    assert mission.returncode == 0, mission.stderr[-2000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["markers"] >= 4
    for service in (markers, record, recorder):
        assert service.proc.poll() is None, f"{service.name} died:\n{service.output[-2000:]}"
    assert "recording stopped after" in record.output and "No space left on device" in record.output
    assert "disk full" in recorder.output or "repaired" in recorder.output
    assert "Traceback" not in record.output + recorder.output + markers.output
    for service in (record, recorder, markers):
        assert service.stop(signal.SIGINT) == 0
    assert verify(small_disk / "mission.rrd").returncode == 0  # stopped while its footer fitted
    read = LogRead()
    messages = list(read_log(small_disk / "mission.mcap", topic_types(), read=read))
    assert messages and read.cut and read.messages == len(messages)
    for line in (small_disk / "markers.jsonl").read_text().splitlines():
        json.loads(line)  # every line written is whole


def test_markers_and_a_mission_on_a_full_disk_drive_on_and_name_it(mesh: LocalMesh, small_disk: Path):
    """Someone else fills the disk: the markers keep theirs in memory, the mission says it
    in one line, and the Rerun recorder, whose file writer then fails (after which the
    SDK's flush and close block forever), repairs its file and still stops cleanly."""
    mesh.start_sim()
    mesh.start("odometry")
    mesh.start("controller")
    markers = mesh.start("markers", "--file", str(small_disk / "markers.jsonl"))
    recorder = mesh.start("recorder", "--save", str(small_disk / "mission.rrd"), "--no-png")
    mesh.wait_until_answering("sim", "odometry", "controller", "markers", "recorder")
    fill(small_disk / "filler")
    wait_for(lambda: "repaired" in recorder.output, timeout=30, what="the recorder's repair of its file")
    fill(small_disk / "filler.2")  # the room the repair gave back
    mission = run_cli("mission", "boxes", "--laps", "1", "--connect", mesh.endpoint, "--run-dir", str(small_disk))
    assert mission.returncode == 1
    assert mission.stderr.strip().splitlines()[-1] == (
        f"wheelmesh mission: error: disk full: cannot write {small_disk / 'summary.json'} (No space left on device)")
    # Every drive was marked (kept in memory, said per marker); the file holds no torn line.
    assert markers.output.count("kept in memory only") == 6  # start, four drives, end
    assert markers.proc.poll() is None and (small_disk / "markers.jsonl").read_bytes() == b""
    assert recorder.proc.poll() is None and "repaired" in recorder.output, recorder.output[-2000:]
    assert recorder.stop(signal.SIGINT) == 0, recorder.output[-2000:]
    # Its own lines only: none of the SDK's warnings of a stream without its file.
    assert all(line.startswith("ERROR wheelmesh.recorder: ") for line in not_info(recorder.output)), recorder.output
    assert verify(small_disk / "mission.rrd").returncode == 0  # what was whole, and a footer


# Zenoh's own warning, at any session's opening on a loaded machine (gossip had not linked
# every peer within its scouting delay): nothing to do with the disk.
SESSION_OPENING = "Scouting delay elapsed before start conditions are met"


def not_info(output: str) -> list[str]:
    """A service's lines that are not its own INFO lines, its time stamps taken off: its
    errors, warnings (the SDK's among them) and any traceback."""
    lines = (re.sub(r"^\d{4}-\d\d-\d\d [\d:,]+ ", "", line) for line in output.splitlines())
    return [line for line in lines if not line.startswith("INFO ") and SESSION_OPENING not in line]


def test_a_recorder_started_on_a_full_disk_says_so_in_one_line_and_runs_on(mesh: LocalMesh, small_disk: Path):
    """It was a 20-line traceback from the SDK's first write (`set_sinks`); now one line,
    and the recorder runs on (as `record` does: `up` would restart it into the same disk),
    with no picture to fail on that disk too."""
    mesh.start_sim()
    mesh.wait_until_answering("sim")
    fill(small_disk / "filler")
    recorder = mesh.start("recorder", "--save", str(small_disk / "mission.rrd"))
    mesh.wait_until_answering("recorder")
    mesh.let_time_run()
    time.sleep(1.0)
    assert recorder.alive()
    assert recorder.stop(signal.SIGINT) == 0
    path = small_disk / "mission.rrd"
    assert not_info(recorder.output) == [f"ERROR wheelmesh.recorder: cannot write the recording {path} (disk full: "
                                         "0 kB left): nothing is recorded to it; the mesh goes on"], recorder.output
    assert not path.exists() and not path.with_suffix(".png").exists()


def test_replay_and_calibrate_read_a_cut_recording_up_to_its_last_whole_chunk(mesh: LocalMesh, tmp_path: Path):
    mesh.start_sim()
    mesh.start("odometry")
    mesh.start("controller")
    mesh.start("markers", "--file", str(tmp_path / "markers.jsonl"))
    record = mesh.start("record", "--output", str(tmp_path / "mission.mcap"))
    mesh.wait_until_answering("sim", "odometry", "controller", "markers", "record")
    mission = run_cli("mission", "boxes", "--laps", "1", "--connect", mesh.endpoint, "--run-dir", str(tmp_path))
    assert mission.returncode == 0, mission.stderr[-2000:]
    record.proc.kill()  # no summary, no index: the chunks written so far
    record.proc.wait()
    recording = tmp_path / "mission.mcap"
    read = LogRead()
    whole = sum(1 for _ in read_log(recording, topic_types(), read=read))
    assert read.cut and whole > 1000
    calibrated = run_cli("calibrate", "--from", str(recording), "--output", str(tmp_path / "calibration.toml"))
    assert calibrated.returncode == 0, calibrated.stderr
    assert f"{recording} is cut (its recorder did not finish it): read its first" in calibrated.stderr
    replay = subprocess.run([sys.executable, "-m", "services.cli", "replay", str(recording), "--robot", "replayed",
                             "--keys", "state", "--connect", mesh.endpoint], cwd=REPO, capture_output=True, text=True,
                            timeout=120)
    assert replay.returncode == 0, replay.stderr
    assert "is cut" in replay.stderr and "Traceback" not in replay.stderr
