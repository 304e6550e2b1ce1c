"""The Rerun recorder as a real process, its .rrd read back with rerun.chunk.

rerun-sdk 0.41 has no `rerun.dataframe`: the file is read chunk by chunk with
`rerun.chunk.RrdReader`, and checked with `rerun rrd verify`.
"""

from __future__ import annotations

import signal
import time
from collections import Counter
from pathlib import Path

import pyarrow
import pytest
import rerun.chunk as rc
from recordings import last_text, stamps_of, verify

from shared.contract.messages import (
    GroundTruth,
    Marker,
    MarkRequest,
    Odometry,
    OdometryBatch,
    ServiceStats,
    StateBatch,
    odometry_rows,
    state_rows,
)
from shared.mesh.bus import RequestError
from shared.mesh.wheel_driver import LockstepWheelDriver

from conftest import LocalMesh, wait_for

pytestmark = pytest.mark.integration


def rows_per_entity(path: Path, *, temporal: bool = False) -> Counter[str]:
    """Rows per entity; `temporal`: only those on a timeline (not the static styling)."""
    rows: Counter[str] = Counter()
    for chunk in rc.RrdReader(path).stream():
        if not (temporal and chunk.is_static):
            rows[chunk.entity_path] += chunk.num_rows
    return rows


def last_translation(path: Path, entity: str) -> list[float]:
    last_time, last = None, None
    for chunk in rc.RrdReader(path).stream():
        if chunk.entity_path != entity or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        times = batch.column("sim_time").cast(pyarrow.int64()).to_pylist()
        translations = batch.column("Transform3D:translation").to_pylist()
        for stamp, translation in zip(times, translations, strict=True):
            if last_time is None or stamp >= last_time:
                last_time, last = stamp, translation[0]
    return last


def test_recording_holds_every_sample_and_the_last_pose_and_verifies(mesh: LocalMesh, tmp_path: Path):
    rrd = tmp_path / "mission.rrd"
    mesh.start_sim()  # no participant yet: time stands still
    mesh.start("markers", "--file", str(tmp_path / "markers.jsonl"))
    recorder = mesh.start("recorder", "--save", str(rrd))
    mesh.wait_until_answering("recorder")
    odoms: list[Odometry] = []
    truths: dict[int, GroundTruth] = {}  # by stamp: the sim publishes a tick again when it waits long
    mesh.bus.subscribe(mesh.keys.odom_batch, OdometryBatch, lambda batch: odoms.extend(odometry_rows(batch)))
    ticks: dict[int, int] = {}

    def on_state(batch: StateBatch) -> None:
        for clock, _joints, truth in state_rows(batch):
            truths[truth.stamp_ns], ticks[clock.stamp_ns] = truth, clock.tick

    mesh.bus.subscribe(mesh.keys.state, StateBatch, on_state)
    driver = LockstepWheelDriver(mesh.bus, mesh.keys, timeout=20.0, with_odometry=True)
    mesh.start("odometry")
    driver.start()
    driver.drive(3.0, 3.0, 2.0)
    driver.drive(-0.5, 0.5, 2.0)
    mark = mesh.bus.request(mesh.keys.markers_mark, MarkRequest(stamp_ns=driver.clock.stamp_ns, label="here"),
                            Marker)
    driver.drive(2.0, 3.0, 2.0)
    end = driver.snapshot()
    # Freeze time (the sim holds when no participant is left) and stop the recorder.
    mesh.services["odometry"].stop(signal.SIGTERM)
    mesh.bus.close()
    mesh._bus = None
    wait_for(lambda: _caught_up(mesh), timeout=20, what="the recorder to catch up")
    assert recorder.stop(signal.SIGTERM) == 0
    assert verify(rrd).returncode == 0
    rows = rows_per_entity(rrd)
    for entity in ("/world/boxes", "/world/course", "/world/ground", "/world/markers", "/description",
                   "/plots/error", "/plots/wheels", "/world/estimate/body",
                   "/world/robot/visual_geometries/left_wheel/visual_0", "/world/robot/joints/left_wheel_joint"):
        assert rows[entity] > 0, entity
    description = last_text(rrd, "/description")
    assert "world **boxes**" in description and "from the truth" in description, description
    # One pose per row of the batches, at exactly the instants the test saw, on both timelines.
    timed = rows_per_entity(rrd, temporal=True)
    assert timed["/world/estimate"] == timed["/plots/error"] == len(odoms) > 300
    assert timed["/world/robot"] == timed["/plots/wheels"] == len(truths)
    assert sorted(stamps_of(rrd, "/world/estimate")) == sorted(m.stamp_ns for m in odoms)
    assert sorted(stamps_of(rrd, "/world/robot")) == sorted(truths)
    assert sorted(stamps_of(rrd, "/world/robot", "tick")) == sorted(ticks.values())
    # The trajectories: one strip per second of sim time, stamped at its last pose.
    seconds = {stamp // 1_000_000_000 for stamp in truths}
    assert timed["/world/trajectory/true"] == len(seconds)
    assert max(stamps_of(rrd, "/world/trajectory/true")) == max(truths)
    assert end.odom.stamp_ns == max(m.stamp_ns for m in odoms)
    assert last_translation(rrd, "/world/estimate") == pytest.approx([end.odom.x, end.odom.y, 0.0], abs=1e-6)
    assert rows["/world/markers"] == 1 and mark.label == "here"
    assert (tmp_path / "mission.png").stat().st_size > 1000
    assert "recording finalised" in recorder.output


def _caught_up(mesh: LocalMesh) -> ServiceStats | None:
    """The recorder's stats once its counts stop changing (time is frozen)."""
    try:
        before = mesh.bus.request(mesh.keys.stats("recorder"), None, ServiceStats, timeout=2.0)
        time.sleep(0.5)
        after = mesh.bus.request(mesh.keys.stats("recorder"), None, ServiceStats, timeout=2.0)
    except RequestError:
        return None
    return after if after.received == before.received else None


def test_a_recording_stopped_with_sigterm_mid_stream_verifies(mesh: LocalMesh, tmp_path: Path):
    rrd = tmp_path / "live.rrd"
    mesh.start_sim("--realtime-factor", "20")
    mesh.start("odometry")
    recorder = mesh.start("recorder", "--save", str(rrd))
    mesh.wait_until_answering("recorder", "odometry")
    mesh.let_time_run()
    wait_for(lambda: mesh.bus.request(mesh.keys.stats("recorder"), None, ServiceStats)
             .received.get(mesh.keys.odom_batch, 0) > 500, timeout=30, what="data flowing")
    assert recorder.stop(signal.SIGTERM) == 0
    result = verify(rrd)
    assert result.returncode == 0, result.stderr
    assert rows_per_entity(rrd)["/world/estimate"] > 500
