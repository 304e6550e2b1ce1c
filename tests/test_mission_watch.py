"""The boxes mission's view of the mesh (MissionWatch) beside a fake bus: what makes a wait
give up, and with which words."""

from __future__ import annotations

import time

import pytest

from services.tools import mission_watch
from services.tools.mission_watch import MissionWatch
from shared.contract.keys import Keys
from shared.contract.messages import ControllerStatus

from fakes import FakeBus

KEYS = Keys()


def status(stamp_s: float, waiting_for: str = "") -> ControllerStatus:
    return ControllerStatus(stamp_ns=int(stamp_s * 1e9), mode="closed-loop", queue_length=0, current_action="idle",
                            goals_done=3, goals_total=3, actions_done=0, left=0.0, right=0.0, instance=1,
                            waiting_for=waiting_for)


def test_a_hold_after_the_last_goal_ends_the_wait_for_the_end_instant_with_what_is_held_for(monkeypatch):
    # The odometry gone as the lap ends: the world stands before the end instant's tick,
    # and the mission says why rather than that sim time did not come.
    monkeypatch.setattr(mission_watch, "ODOMETRY_MISSING_S", 0.2)
    bus = FakeBus()
    watch = MissionWatch(bus, KEYS)
    bus.put(KEYS.controller_status, status(39.6))
    bus.put(KEYS.controller_status, status(39.667, waiting_for="the odometry of sim time 39.667 s"))
    started = time.monotonic()
    with pytest.raises(RuntimeError, match="held the world for 0.2 s waiting for the odometry of sim time 39.667 s"):
        watch.wait(lambda: watch.status is not None and watch.status.stamp_ns >= 39_850_000_000,
                   "sim time 39.850 s", timeout=10.0)
    assert time.monotonic() - started < 5.0


def test_a_hold_that_ends_in_time_does_not_end_the_wait(monkeypatch):
    monkeypatch.setattr(mission_watch, "ODOMETRY_MISSING_S", 0.3)
    bus = FakeBus()
    watch = MissionWatch(bus, KEYS)
    bus.put(KEYS.controller_status, status(10.0, waiting_for="the odometry of sim time 10.000 s"))
    watch.take()
    bus.put(KEYS.controller_status, status(10.1))  # the odometry answered: the world moves on
    bus.put(KEYS.controller_status, status(12.0))
    time.sleep(0.4)
    watch.wait(lambda: watch.status.stamp_ns >= 12_000_000_000, "sim time 12.000 s", timeout=2.0)
    assert watch.held_for is None
