"""The sim's tick measured in one process (services/nodes/sim/tick_cost.py, what `bench
--only sim_tick` runs): its rows are the same bits run after run, and its times add up."""

from __future__ import annotations

from services.nodes.sim.tick_cost import measure
from shared.contract.realism import Realism

NOISY = Realism(seed=3, encoder_counts=4096, slip_left=1e-4, slip_right=1e-4, motor_noise=0.01)


def test_the_same_drive_publishes_the_same_rows_to_the_bit_and_another_robot_other_rows():
    ideal, again, noisy = measure(300, Realism()), measure(300, Realism()), measure(300, NOISY)
    assert ideal["digest"] == again["digest"] != noisy["digest"]
    assert ideal["ticks"] == 300 and 0 < ideal["physics_us"] < ideal["tick_us"]
