"""The lockstep barrier and the command schedule as pure state machines
(shared/core/barrier.py)."""

from __future__ import annotations

from shared.core.barrier import CommandSchedule, LockstepBarrier


def test_an_empty_barrier_waits_for_nobody():
    barrier = LockstepBarrier()
    assert barrier.empty and barrier.waiting_for(0) == [] and barrier.reach() is None


def test_the_sim_steps_every_tick_below_the_smallest_promise_and_no_further():
    barrier = LockstepBarrier()
    assert barrier.join("controller") and barrier.join("driver")
    assert not barrier.join("controller")  # a repeated token changes nothing
    assert barrier.waiting_for(0) == ["controller", "driver"]  # joined: time holds
    barrier.promise("controller", 600)
    barrier.promise("driver", 100)
    assert barrier.reach() == 100
    assert barrier.waiting_for(99) == [] and barrier.waiting_for(100) == ["driver"]
    barrier.promise("driver", 1000)
    assert barrier.waiting_for(599) == [] and barrier.waiting_for(600) == ["controller"]


def test_a_stranger_is_ignored_and_a_participant_that_leaves_is_not_waited_for():
    barrier = LockstepBarrier()
    barrier.join("controller")
    barrier.promise("stranger", 10**18)
    assert barrier.until == {"controller": -1}
    assert barrier.leave("controller") and not barrier.leave("controller")
    assert barrier.empty


def test_a_promise_never_moves_back():
    barrier = LockstepBarrier()
    barrier.join("controller")
    barrier.promise("controller", 200)
    barrier.promise("controller", 100)  # overtaken on the wire
    assert barrier.waiting_for(150) == []


def test_the_schedule_gives_the_rates_of_the_segment_in_force_and_a_new_plan_replaces_the_rest():
    schedule = CommandSchedule()
    assert schedule.at(0) is None
    schedule.add([(0, 3.0, 3.0), (100, 0.0, 0.0), (200, -1.0, 1.0)], until_ns=300)
    assert [schedule.at(t) for t in (0, 99, 100, 199, 200, 299, 300)] == \
        [(3.0, 3.0), (3.0, 3.0), (0.0, 0.0), (0.0, 0.0), (-1.0, 1.0), (-1.0, 1.0), None]  # nothing said past 300
    schedule.add([(150, 2.0, 2.0)], until_ns=400)  # replans from 150 on: the segment at 200 is gone
    assert [schedule.at(t) for t in (120, 150, 250, 399)] == [(0.0, 0.0), (2.0, 2.0), (2.0, 2.0), (2.0, 2.0)]
    schedule.forget_before(160)
    assert len(schedule) == 1 and schedule.at(160) == (2.0, 2.0)
