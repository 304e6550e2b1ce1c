"""Where a mesh's threads run: the sim's stepping thread alone on a core of its own, every
other thread (its Zenoh threads, every other service) on the rest, the passive consumers
at a lower priority.

Why (measured in closed loop on 2 cores before this module; docs/results.md, "Placement"): the sim's main thread
is the critical path (physics, then the promise it waits for), and on shared cores it
competes with ~20 deliveries per control period; alone on a core it halved closed-loop
wall time in 5 of 5 pairs. Pinning the whole sim process instead measured far worse (its
own Zenoh threads then compete with it), so this is per thread: Linux affinity belongs
to a thread, and a thread starts with its creator's.

Nothing here changes what is computed: lockstep runs stay bit-identical. Off by default
(`--placement auto` turns it on): a sim alone on its core can run far ahead of the passive
consumers on the shared one (docs/results.md).
"""

from __future__ import annotations

import logging
import os
import threading
from dataclasses import dataclass

log = logging.getLogger("wheelmesh.placement")
PASSIVE_NICENESS = 10  # the recorders and the markers: they follow, nobody waits for them


@dataclass(frozen=True)
class Placement:
    """The sim's core and the cores of everything else."""

    sim_core: int
    other_cores: frozenset[int]

    @classmethod
    def for_this_machine(cls) -> Placement | None:
        """The last core this process may use for the sim, the others for the rest; None
        on a single core (nothing to place)."""
        allowed = sorted(os.sched_getaffinity(0))
        if len(allowed) < 2:
            return None
        return cls(allowed[-1], frozenset(allowed[:-1]))


def pin_this_thread_alone(core: int) -> None:
    """The calling thread on `core` alone, every other thread of this process on the other
    cores it may use (threads started later inherit their creator's: start them first).
    ValueError if `core` is not one of this process's cores or is the only one."""
    allowed = os.sched_getaffinity(0)
    others = allowed - {core}
    if core not in allowed or not others:
        raise ValueError(f"core {core}: this process may use cores {sorted(allowed)}; it needs that one and another")
    me = threading.get_native_id()
    for task in os.listdir("/proc/self/task"):
        tid = int(task)
        try:
            os.sched_setaffinity(tid, {core} if tid == me else others)
        except ProcessLookupError:
            continue  # a thread that ended meanwhile
    log.info("stepping thread on core %d alone; the process's other threads on %s", core, sorted(others))


def place_process(pid: int, cores: frozenset[int], *, passive: bool = False) -> None:
    """A service process on `cores` (the threads it starts from now on inherit them), and
    at a lower priority if `passive`. A process that already ended is left alone."""
    try:
        os.sched_setaffinity(pid, cores)
        if passive:
            os.setpriority(os.PRIO_PROCESS, pid, PASSIVE_NICENESS)
    except ProcessLookupError:
        pass
