"""Following one robot's state and odometry streams for a recording: every row once and in
order, across a late start, a link that went down and a simulator that restarted.

A `StreamFollower` hands on only rows it has not handed on before. A tick gap (the
recorder's first batch, or ticks missing) is fetched from the sim's and the odometry's
histories first; what arrives meanwhile waits in a backlog, so rows still go out in time
order. It writes nothing: what to do with the rows is its owner's (the Rerun track).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from shared.contract.keys import Keys
from shared.contract.messages import OdometryBatch, StateBatch, rows_after
from shared.mesh.batch_history import fetch_history
from shared.mesh.bus import Bus, RequestError
from shared.mesh.session import Interrupted
from shared.mesh.sim_epoch import EpochCheck

GAP_RETRY_S = 1.0  # wall s between attempts to fetch missed rows (our link may still be coming back)
GAP_GIVE_UP_S = 60.0


@dataclass
class _Gap:
    """Rows missed: state after `after_state_ns` (tick `after_tick`; None: the recorder's
    first batch, nothing recorded before) and before `before_ns`, odometry after
    `after_odom_ns`."""

    after_state_ns: int
    after_tick: int | None
    after_odom_ns: int
    before_ns: int
    since: float  # wall clock (time.monotonic()) it was noticed
    states_done: bool = False  # its state rows are fetched and handed on (the odometry's may not be)
    state_rows: int = 0


class StreamFollower:
    """One robot's `state` and `odom/batch` streams as rows never handed on before:
    `record_state(batch, first)` gets a batch whose rows from `first` on are fresh,
    `record_odometry(batch)` a batch of fresh rows. The owner calls `fill_gap()` again
    when `gap` is set and `next_gap_try` has come (a fetch that failed is retried)."""

    def __init__(self, bus: Bus, keys: Keys, log: logging.Logger, *,
                 record_state: Callable[[StateBatch, int], None], record_odometry: Callable[[OdometryBatch], None]):
        self.bus = bus
        self.keys = keys
        self.log = log
        self.record_state = record_state
        self.record_odometry = record_odometry
        self.last_state_ns = -1  # the newest row of the sim's state handed on
        self.last_tick: int | None = None  # its tick (a gap after it is fetched from the sim's history)
        self.last_odom_ns = -1  # the newest odometry row handed on
        self.epoch: int | None = None  # the sim run followed
        self.epochs = EpochCheck(bus, keys)  # a new epoch is checked before the stream starts again from zero
        self.gap: _Gap | None = None  # rows missed, being fetched
        self.backlog: list[StateBatch | OdometryBatch] | None = None  # what arrived meanwhile, in order
        self.next_gap_try = 0.0

    def on_state(self, batch: StateBatch) -> None:
        if batch.epoch != self.epoch:
            if self.epoch is not None and not self.epochs.confirmed(batch.epoch):
                self.bus.count_malformed("state (unconfirmed epoch)", f"epoch {batch.epoch}: no simulator answers "
                                         f"for it (following {self.epoch})")
                return
            if self.epoch is not None:  # a restarted sim: its time starts again at zero
                self.log.warning("the simulator restarted (epoch %d): recording its rows from zero", batch.epoch)
                self.last_state_ns, self.last_tick, self.last_odom_ns = -1, None, -1
            self.epoch = batch.epoch
        if self.backlog is not None:
            self.backlog.append(batch)
            return
        fresh = [i for i, stamp in enumerate(batch.stamp_ns) if stamp > self.last_state_ns]
        if not fresh:
            return  # a tick published again
        if self.last_tick is None or batch.tick[fresh[0]] > self.last_tick + 1:
            # The first batch, or ticks missing (we were stopped, a link went down): what
            # the sim and the odometry still have comes first; until it has come, newer
            # batches wait in the backlog.
            self.gap = _Gap(self.last_state_ns, self.last_tick, self.last_odom_ns, batch.stamp_ns[fresh[0]],
                            since=time.monotonic())
            self.backlog = [batch]
            self.fill_gap()
            return
        self._hand_on_state(batch)

    def on_odometry(self, batch: OdometryBatch) -> None:
        if not batch.stamp_ns:  # a reset's state (OdometryBatch.resume): no pose to draw
            return
        if self.backlog is not None:
            self.backlog.append(batch)
            return
        if self.last_odom_ns < 0 and batch.stamp_ns[0] > 0:  # the first: what the odometry has from before
            try:
                for earlier in fetch_history(self.bus, self.keys.odom_history, OdometryBatch, -1, batch.stamp_ns[0]):
                    self._hand_on_odometry(earlier)
            except (RequestError, Interrupted) as exc:  # Interrupted: stopping, and this batch is still ours
                self.log.warning("no odometry history before sim time %.3f s: %s", batch.stamp_ns[0] * 1e-9, exc)
        self._hand_on_odometry(batch)

    def fill_gap(self) -> None:
        """The gap's state rows, then its odometry rows, from the publishers' histories;
        a fetch that fails is tried again later (`next_gap_try`) for what is still missing.
        The state rows go on as soon as they come: after a cut, the odometry's host can
        answer seconds after the sim's does, and a stop meanwhile keeps them."""
        gap = self.gap
        try:
            if not gap.states_done:
                self._hand_on_gap_states(gap)
            odometry = [] if gap.after_tick is None else fetch_history(self.bus, self.keys.odom_history,
                                                                       OdometryBatch, gap.after_odom_ns)
        except Interrupted:
            # Stopping (perhaps in the recorder's last handling of its inbox): `finish()`
            # records what waited after a hole. Raised on, it would end the recorder's stop
            # before its last flush, and every row still buffered would be lost.
            return
        except RequestError as exc:
            if time.monotonic() - gap.since < GAP_GIVE_UP_S:
                self.log.info("rows missed before sim time %.3f s not fetched yet (%s): trying again",
                              gap.before_ns * 1e-9, exc)
                self.next_gap_try = time.monotonic() + GAP_RETRY_S
                return
            self.log.warning("could not fetch the rows missed before sim time %.3f s: %s", gap.before_ns * 1e-9, exc)
            odometry = []
        for batch in odometry:
            self._hand_on_odometry(batch)
        self.log.info("caught up on %d state and %d odometry row(s) of %s before sim time %.3f s",
                      gap.state_rows, sum(len(b.stamp_ns) for b in odometry), self.keys.sim_history,
                      gap.before_ns * 1e-9)
        self._hand_on_backlog(gap)

    def _hand_on_gap_states(self, gap: _Gap) -> None:
        """The gap's state rows that the sim still has, handed on (RequestError if it
        does not answer)."""
        states = fetch_history(self.bus, self.keys.sim_history, StateBatch, gap.after_state_ns, gap.before_ns)
        if states and gap.after_tick is not None and states[0].tick[0] > gap.after_tick + 1:
            # The oldest row the sim still has is later than the gap's start.
            self.bus.count_missed("state rows (beyond the sim's history)", states[0].tick[0] - gap.after_tick - 1)
        for batch in states:
            self._hand_on_state(batch)
        gap.states_done, gap.state_rows = True, sum(len(b.stamp_ns) for b in states)

    def finish(self) -> None:
        """At stop, with a gap still not fetched: the rows that arrived meanwhile are handed
        on all the same (the gap left a hole, counted as missed), not lost with the process."""
        if self.gap is None:
            return
        self.log.warning("stopping before the %s missed before sim time %.3f s were fetched: the %d batch(es) "
                         "since are recorded after a hole", "odometry rows" if self.gap.states_done else "rows",
                         self.gap.before_ns * 1e-9, len(self.backlog))
        self._hand_on_backlog(self.gap)

    def _hand_on_backlog(self, gap: _Gap) -> None:
        """What waited in the backlog while `gap` was fetched, after the gap's rows."""
        backlog, self.backlog, self.gap = self.backlog, None, None
        first_tick = next(b for b in backlog if isinstance(b, StateBatch)).tick[0]
        if self.last_tick is None or first_tick > self.last_tick + 1:
            if gap.after_tick is not None:
                self.bus.count_missed("state rows (beyond the sim's history)", first_tick - self.last_tick - 1)
            self.last_tick = first_tick - 1  # recorded as a hole (or the start), not looked for again
        for batch in backlog:
            (self.on_state if isinstance(batch, StateBatch) else self.on_odometry)(batch)

    def _hand_on_state(self, batch: StateBatch) -> None:
        fresh = [i for i, stamp in enumerate(batch.stamp_ns) if stamp > self.last_state_ns]
        if not fresh:
            return
        self.last_state_ns, self.last_tick = batch.stamp_ns[-1], batch.tick[-1]
        self.record_state(batch, fresh[0])  # rows are in time order: the fresh ones are the last

    def _hand_on_odometry(self, batch: OdometryBatch) -> None:
        if batch.stamp_ns and batch.stamp_ns[0] <= self.last_odom_ns:  # fetched already, or an older run's
            batch = rows_after([batch], self.last_odom_ns, len(batch.stamp_ns))
            if not batch.stamp_ns:
                return
        self.last_odom_ns = batch.stamp_ns[-1]
        self.record_odometry(batch)
