"""Lockstep runs are deterministic: the same mission twice gives the same numbers, bit for
bit, also when another process loads the CPU (the seed's Table 1 lost runs to exactly
that kind of timing)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from conftest import run_up_and_mission

pytestmark = pytest.mark.integration

BURN = "import time\nend = time.monotonic() + 120\nwhile time.monotonic() < end:\n    pass\n"


def poses(summary: dict) -> dict:
    """Both frames of both instants (a dict by moment alone would keep only the last frame)."""
    return {(moment, frame): summary[moment][frame] for moment in ("initial", "final") for frame in ("true", "odom")}


def odometry_values(stream) -> list[tuple[float, float, float]]:
    return [(m.x, m.y, m.theta) for m in stream]


@pytest.mark.parametrize("mode", ["open-loop", "closed-loop"])
def test_two_lockstep_runs_of_a_lap_are_bit_identical(tmp_path, mode):
    first, first_stream, _ = run_up_and_mission(tmp_path / "a", "--mode", mode)
    second, second_stream, _ = run_up_and_mission(tmp_path / "b", "--mode", mode)
    assert poses(first) == poses(second)
    # (sim_time_s may differ by a nanosecond: stamps are rounded from the step count)
    assert [{k: v for k, v in lap.items() if k != "sim_time_s"} for lap in first["laps"]] == \
        [{k: v for k, v in lap.items() if k != "sim_time_s"} for lap in second["laps"]]
    assert len(first_stream) > 7000  # the whole lap, every tick
    assert odometry_values(first_stream) == odometry_values(second_stream)


def test_a_run_with_the_recorder_under_cpu_load_is_bit_identical_to_a_quiet_one_without(tmp_path):
    quiet, quiet_stream, _ = run_up_and_mission(tmp_path / "quiet")
    burners = [subprocess.Popen([sys.executable, "-c", BURN]) for _ in range(2)]  # both cores busy
    try:
        # The recorder's catch-up keeps the sim busy while the mission holds it to start:
        # the run counts from the tick the new world started at, whenever that is.
        loaded, loaded_stream, _ = run_up_and_mission(tmp_path / "loaded", record=True)
    finally:
        for burner in burners:
            burner.kill()
            burner.wait()
    assert poses(quiet) == poses(loaded)
    assert odometry_values(quiet_stream) == odometry_values(loaded_stream)
    assert loaded["wall_time_s"] > 0 and quiet["realtime_factor"] > 0
