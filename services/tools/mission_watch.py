"""What a boxes mission knows of the mesh while it runs, from the events it subscribes to:
the controller's newest status and its presence, which of the mission's goals the
controller has done and at which tick, the simulators' presence, and what the
controller holds the world for. Waits on those events, raising as soon as the mission
cannot go on (stopped, the simulator gone for good, the controller lost)."""

from __future__ import annotations

import queue
import time
from collections.abc import Callable
from dataclasses import dataclass

from shared.contract.keys import Keys
from shared.contract.messages import ControllerStatus, GoalsReply
from shared.mesh.bus import Bus, take
from shared.mesh.session import Interrupted

# Wall s the mission waits for a simulator whose token went (a link down, a host cut off):
# a lockstep sim holds time while its participants are away, so waiting loses nothing.
SIM_BACK_TIMEOUT_S = 120.0
ODOMETRY_MISSING_S = 30.0  # wall s a closed loop may hold the world for its odometry before the mission gives up


class ControllerLost(Exception):
    """The controller's lockstep token vanished while goals were outstanding."""


@dataclass(frozen=True)
class _ControllerPresence:
    alive: bool


@dataclass(frozen=True)
class _SimPresence:
    key: str
    alive: bool


@dataclass(frozen=True)
class _Handed:
    """The goals of the mission's last request to a controller: its instance, their labels
    in order, and how many goals it had done before them."""

    instance: int
    labels: list[str]
    done_before: int


class MissionWatch:
    """One robot's controller and the simulators, as events arrive (see the module docstring)."""

    def __init__(self, bus: Bus, keys: Keys, *, say: Callable[[str], None] = lambda _line: None):
        self.bus = bus
        self.say = say  # a line for the user (the simulator gone, and back)
        # Only the (sparse) controller status and tokens: the poses of the instants that
        # matter come from markers, so the mission adds no per-tick load to the mesh.
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.status: ControllerStatus | None = None
        self.controller_present = False
        self.controller_lost = False  # went away since the goals were sent
        self.handed: _Handed | None = None  # the goals the controller has now
        self.finished: dict[str, int] = {}  # goal label -> the stamp its controller counted it done
        self.sims: set[str] = set()  # the simulators' tokens now
        self.sim_gone: tuple[str, float, int] | None = None  # (its token, wall time, sim stamp) when it went
        self.sim_lost: str | None = None  # why the mission cannot go on
        self.sim_away_s = 0.0  # wall s the simulator was away and came back: no wait counts them
        self.held_for: tuple[str, float] | None = None  # what the controller holds the world for, since (wall s)
        self.handlers: dict[type, Callable] = {ControllerStatus: self._on_status,
                                               _ControllerPresence: self._on_controller, _SimPresence: self._on_sim}
        bus.subscribe_to(keys.controller_status, ControllerStatus, self.inbox)
        bus.watch_tokens(keys.lockstep_participant("controller"),
                         lambda _key, alive: self.inbox.put(_ControllerPresence(alive)))
        bus.watch_tokens(keys.sims, lambda key, alive: self.inbox.put(_SimPresence(key, alive)))

    def take(self, timeout: float = 0.05) -> None:
        """Every event that arrives within `timeout`, and those already waiting."""
        try:
            event = take(self.inbox, timeout)
        except queue.Empty:
            return
        while True:
            self.handlers[type(event)](event)
            try:
                event = self.inbox.get_nowait()
            except queue.Empty:
                return

    def wait(self, condition: Callable[[], bool], what: str, timeout: float, *,
             controller_needed: bool = False) -> None:
        deadline = time.monotonic() + timeout
        away_before = self.sim_away_s
        self.take(timeout=0)  # what came while the mission did something else, before it is judged
        while not condition():
            if self.bus.stop.is_set():
                raise Interrupted(f"mission: stopped while waiting for {what}")
            self._check_sim()
            self._check_hold()
            if controller_needed and self.controller_lost:
                raise ControllerLost()
            if time.monotonic() > deadline + self.sim_away_s - away_before + self._away_now():
                raise TimeoutError(f"mission: timed out after {timeout:g} s waiting for {what}")
            self.take()

    def hand(self, labels: list[str], reply: GoalsReply) -> None:
        """The controller of `reply` has these goals now, after those it had before."""
        self.handed = _Handed(reply.instance, labels, reply.goals_total - len(labels))

    def _on_controller(self, event: _ControllerPresence) -> None:
        self.controller_lost |= self.controller_present and not event.alive
        self.controller_present = event.alive

    def _on_status(self, status: ControllerStatus) -> None:
        self._note_progress(status)
        if self.status is None or status.stamp_ns >= self.status.stamp_ns:
            self.status = status
            if not status.waiting_for:
                self.held_for = None
            elif self.held_for is None:
                self.held_for = (status.waiting_for, time.monotonic())

    def _note_progress(self, status: ControllerStatus) -> None:
        """Which of our goals the controller has done, and when (its status changes at the
        tick a goal's drive ends: the stamp of the marker it asks for)."""
        handed = self.handed
        if handed is None or status.instance != handed.instance:
            return
        for label in handed.labels[:max(0, status.goals_done - handed.done_before)]:
            self.finished.setdefault(label, status.stamp_ns)

    def _on_sim(self, event: _SimPresence) -> None:
        """A simulator whose token goes may come back (a link that was down: the same
        epoch); one that restarted (a new epoch: time and world from zero) or stays away
        takes the mission's world with it: nothing to resume."""
        if not event.alive:
            self.sims.discard(event.key)
            if self.status is not None and self.sim_gone is None:
                self.sim_gone = (event.key, time.monotonic(), self.status.stamp_ns)
                self.say(f"mission: the simulator went away at sim time {self.status.stamp_ns * 1e-9:.1f} s (a link "
                         f"down? its host cut off?): waiting up to {SIM_BACK_TIMEOUT_S:g} s for it")
            return
        self.sims.add(event.key)
        if self.sim_gone is None:
            return
        key, since, stamp_ns = self.sim_gone
        self.sim_gone = None
        self.sim_away_s += time.monotonic() - since
        if event.key == key:
            self.say(f"mission: the simulator is back after {time.monotonic() - since:.1f} s (the same run): going on")
        else:
            self.sim_lost = (f"the simulator went away at sim time {stamp_ns * 1e-9:.1f} s and another run of it "
                             "started (its world and time are new): run the mission again")

    def _check_hold(self) -> None:
        """Any wait, not only the goals': a hold near the lap's end stops the world before
        the end instant's tick as surely as one mid-lap."""
        if self.held_for is not None and time.monotonic() - self.held_for[1] > ODOMETRY_MISSING_S:
            raise RuntimeError(f"the controller has held the world for {ODOMETRY_MISSING_S:g} s waiting for "
                               f"{self.held_for[0]}: is the odometry running (or waiting for odom/reset)?")

    def _away_now(self) -> float:
        """Wall s the simulator has been away, if it is now."""
        return time.monotonic() - self.sim_gone[1] if self.sim_gone is not None else 0.0

    def _check_sim(self) -> None:
        if self.sim_lost is None and self.sim_gone is not None:
            _key, since, stamp_ns = self.sim_gone
            if time.monotonic() - since > SIM_BACK_TIMEOUT_S:
                self.sim_lost = (f"the simulator went away at sim time {stamp_ns * 1e-9:.1f} s and did not come "
                                 f"back within {SIM_BACK_TIMEOUT_S:g} s: run the mission again")
        if self.sim_lost is not None:
            raise RuntimeError(self.sim_lost)
