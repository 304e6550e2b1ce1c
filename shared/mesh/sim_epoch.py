"""Whether a new sim epoch seen in a `state` batch is a simulator's.

A `state` batch with another epoch says "the simulator restarted": its followers then
drop what belonged to the old run (the controller its goals, the odometry its encoder
baseline, the recorder its place in the stream). In a plain mesh anyone may publish on
`state`, so a new epoch is only a claim, and one the mesh can check: the simulator of
that run holds the token `sim/alive/<epoch>` and answers `sim/info` with that epoch.
`EpochCheck.confirmed` asks both; a follower drops nothing on a claim it refutes, and
skips the batch (counted as malformed).

A real restart is confirmed on the first batch that comes once the new sim answers (a
lockstep sim publishes its waiting tick again every second), so a refuted epoch is
asked about again, but not more than once per RECHECK_AFTER_S, whatever the number of
forged epochs: a flood of forged batches costs a query a second at most.
"""

from __future__ import annotations

import time

from shared.contract.keys import Keys
from shared.contract.messages import SimInfo
from shared.mesh.bus import Bus

CONFIRM_TIMEOUT_S = 1.0  # wall s to wait for the simulators' answers
RECHECK_AFTER_S = 0.5  # wall s between two checks (a sim's token may still be on its way)


class EpochCheck:
    """Checks the claim of a new epoch against the simulators that answer (see the module)."""

    def __init__(self, bus: Bus, keys: Keys):
        self.bus = bus
        self.keys = keys
        self.last_check = -RECHECK_AFTER_S  # wall s (time.monotonic())

    def confirmed(self, epoch: int) -> bool:
        """A simulator of run `epoch` answers for it now."""
        now = time.monotonic()
        if now - self.last_check < RECHECK_AFTER_S:
            return False
        self.last_check = now
        answering = {info.epoch for info in self.bus.request_all(self.keys.sim_info, None, SimInfo,
                                                                 timeout=CONFIRM_TIMEOUT_S)}
        return epoch in answering and bool(self.bus.tokens(self.keys.sim_alive(epoch), timeout=CONFIRM_TIMEOUT_S))
