"""The lockstep barrier as a pure state machine (shared/core/barrier.py)."""

from __future__ import annotations

from shared.core.barrier import COMMAND_DUE, LockstepBarrier


def test_an_empty_barrier_waits_for_nobody():
    barrier = LockstepBarrier()
    assert barrier.empty and barrier.waiting_for(0, -1) == []


def test_the_tick_waits_until_every_participant_has_acknowledged_it():
    barrier = LockstepBarrier()
    assert barrier.join("odometry") and barrier.join("controller")
    assert not barrier.join("odometry")  # a repeated token changes nothing
    assert barrier.waiting_for(100, -1) == ["controller", "odometry"]
    barrier.ack("odometry", 100, commanded=False)
    assert barrier.waiting_for(100, -1) == ["controller"]
    barrier.ack("controller", 100, commanded=False)
    assert barrier.waiting_for(100, -1) == []
    assert barrier.waiting_for(200, -1) == ["controller", "odometry"]


def test_an_announced_command_is_waited_for_until_it_arrives():
    barrier = LockstepBarrier()
    barrier.join("controller")
    barrier.ack("controller", 100, commanded=True)
    assert barrier.waiting_for(100, newest_command_ns=50) == [COMMAND_DUE]
    assert barrier.waiting_for(100, newest_command_ns=100) == []


def test_a_stranger_is_ignored_and_a_participant_that_leaves_is_not_waited_for():
    barrier = LockstepBarrier()
    barrier.join("controller")
    barrier.ack("stranger", 100, commanded=True)
    assert barrier.acked == {"controller": -1} and barrier.awaited_command_ns == -1
    assert barrier.leave("controller") and not barrier.leave("controller")
    assert barrier.empty


def test_an_old_acknowledgement_never_moves_a_participant_back():
    barrier = LockstepBarrier()
    barrier.join("odometry")
    barrier.ack("odometry", 200, commanded=False)
    barrier.ack("odometry", 100, commanded=False)  # overtaken on the wire
    assert barrier.waiting_for(200, -1) == []
