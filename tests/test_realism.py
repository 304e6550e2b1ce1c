"""An imperfect robot, in a controlled way: quantised encoders, slip whose variance grows
with the distance rolled, noisy motors; seeded, so that a lockstep run stays
bit-identical for a seed (services/nodes/sim/realism.py)."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest

from services.nodes.sim.realism import Imperfections
from shared.contract.realism import PRESETS, Realism, load_realism

from conftest import run_cli, run_up_and_mission

RADII = (0.05, 0.05)


def test_quantised_encoders_report_whole_counts_never_ahead_of_the_wheel():
    counts = 1024
    step = 2 * math.pi / counts
    encoders = Imperfections(Realism(encoder_counts=counts), RADII)
    true = np.cumsum(np.full(500, 0.0013))  # less than a count per reading
    readings = [encoders.measure([angle, -angle]) for angle in true]
    for (left, right), angle in zip(readings, true, strict=True):
        assert left / step == pytest.approx(round(left / step), abs=1e-9)
        assert 0.0 <= angle - left < step and 0.0 <= -angle - right < step  # floor: within one count behind
    increments = {round((b[0] - a[0]) / step) for a, b in zip(readings, readings[1:], strict=False)}
    assert increments == {0, 1}  # a count at a time, as a real encoder


def test_slip_grows_the_variance_of_measured_travel_with_the_distance_rolled():
    slip, rolled, ticks, runs = 1e-6, 0.06, 50, 2000  # rad per tick: 3 mm at r = 0.05 m
    ends = []
    for seed in range(runs):
        encoders = Imperfections(Realism(slip=slip, seed=seed), RADII)
        encoders.measure([0.0, 0.0])
        for tick in range(1, ticks + 1):
            measured = encoders.measure([rolled * tick, 0.0])
        ends.append(measured[0] * RADII[0])  # m the left encoder says it rolled
    distance = rolled * ticks * RADII[0]
    assert np.mean(ends) == pytest.approx(distance, abs=4 * math.sqrt(slip * distance / runs))
    assert np.var(ends) == pytest.approx(slip * distance, rel=0.1)  # var(ds) = slip * |ds|
    assert measured[1] == 0.0  # a wheel that does not turn reports no slip


def test_the_random_streams_restart_from_the_seed_with_a_new_world():
    realism = Realism(encoder_counts=4096, slip=1e-6, motor_noise=0.05, seed=7)
    imperfections = Imperfections(realism, RADII)

    def life() -> list:
        return [(imperfections.track(3.0, 3.0), imperfections.measure([0.05 * i, 0.04 * i])) for i in range(50)]

    first = life()
    imperfections.restart()
    assert life() == first
    assert Imperfections(msgspec.structs.replace(realism, seed=8), RADII).track(3.0, 3.0) != first[0][0]


def test_presets_and_files_and_their_errors(tmp_path):
    assert PRESETS["ideal"].ideal and not PRESETS["lab"].ideal
    custom = tmp_path / "floor.toml"
    custom.write_text("encoder_counts = 2048\nslip = 1e-8\nseed = 3\n")
    assert load_realism(str(custom)) == Realism(encoder_counts=2048, slip=1e-8, seed=3)
    custom.write_text("slipp = 1\n")
    with pytest.raises(ValueError, match="unknown field `slipp`"):
        load_realism(str(custom))
    for flags, message in ((["--realism", "muddy"], "neither a preset (ideal, lab, rough) nor a file"),
                           (["--slip", "-1"], "slip must be a finite value between 0 and 1"),
                           (["--encoder-counts", "-5"], "encoder_counts must be between 0")):
        result = run_cli("sim", *flags, timeout=60)
        assert result.returncode == 2 and result.stderr.count("\n") == 1 and message in result.stderr, result.stderr


@pytest.mark.integration
def test_a_seeded_noisy_lockstep_run_is_bit_identical_twice_and_another_seed_differs(tmp_path):
    lab = "--sim-arg=--realism=lab"
    first, first_stream, _ = run_up_and_mission(tmp_path / "a", lab)
    second, second_stream, _ = run_up_and_mission(tmp_path / "b", lab)
    other, _, _ = run_up_and_mission(tmp_path / "c", lab, "--sim-arg=--noise-seed=1")
    for moment in ("initial", "final"):
        assert first[moment]["true"] == second[moment]["true"] and first[moment]["odom"] == second[moment]["odom"]
    assert [(m.x, m.y, m.theta) for m in first_stream] == [(m.x, m.y, m.theta) for m in second_stream]
    assert other["final"]["true"] != first["final"]["true"] and other["final"]["odom"] != first["final"]["odom"]
