"""What the simulator's own Python costs per tick beside PyBullet, in one process: the
`Simulator` node in lockstep on a Zenoh session of its own (nobody else on it: its puts
go nowhere), promised one control period (6 ticks) at a time with new wheel rates each
period, as a closed loop promises; PyBullet's share timed around its step.

Run as its own process by `wheelmesh bench --only sim_tick` (`python -m
services.nodes.sim.tick_cost --ticks N`); prints one JSON object. `digest` hashes every
row published but for its run's epoch: a change to the tick that keeps it keeps every bit.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import threading
import time

import msgspec

from services.nodes.sim.physics import Physics
from services.nodes.sim.robot import TrueRobot
from services.nodes.sim.service import Pacing, Simulator
from shared.contract.keys import Keys
from shared.contract.messages import CommandSegment, Horizon
from shared.contract.realism import Realism
from shared.mesh.bus import Bus, Keyed, encode
from shared.mesh.session import build_config, free_port, open_session

PERIOD_TICKS = 6
PARTICIPANT = "controller"


class _Digest:
    """A publisher's stand-in that publishes what it is given and hashes it, but for the
    run's epoch (the wall clock at its start)."""

    def __init__(self, publisher, digest):
        self._publisher, self._digest = publisher, digest

    def put(self, message) -> bytes:
        self._digest.update(encode(msgspec.structs.replace(message, epoch=0)))
        return self._publisher.put(message)


def measure(ticks: int, realism: Realism) -> dict:
    keys = Keys()
    bus = Bus(open_session(build_config(listen=[f"tcp/127.0.0.1:{free_port()}"], connect=[])))
    pacing = Pacing(lockstep=True, realtime_factor=0.0, command_timeout_s=0.5, batch_ticks=30)
    sim = Simulator(bus, keys, threading.Event(), pacing, lambda: Physics(TrueRobot(), physics_hz=pacing.physics_hz),
                    realism=realism)
    try:
        digest = hashlib.sha256()
        for robot in sim.robots:
            robot.state_pub, robot.woken_pub = _Digest(robot.state_pub, digest), _Digest(robot.woken_pub, digest)
        physics_s = [0.0]
        step = sim.physics.step

        def timed_step(steps: int) -> None:
            started = time.perf_counter()
            step(steps)
            physics_s[0] += time.perf_counter() - started

        sim.physics.step = timed_step
        sim.barrier.join(PARTICIPANT)
        key, tb = keys.lockstep_horizon(PARTICIPANT), sim.timebase
        started = time.perf_counter()
        for period in range(ticks // PERIOD_TICKS):
            first = period * PERIOD_TICKS
            rates = 3.0 + math.sin(period * 0.1), 3.0 + math.cos(period * 0.13)
            sim.dispatch(Keyed(key, Horizon(until_ns=tb.tick_stamp_ns(first + PERIOD_TICKS),
                                              commands=[CommandSegment(tb.tick_stamp_ns(first), *rates)],
                                              wake_ns=tb.tick_stamp_ns(first))))
            for _ in range(PERIOD_TICKS):
                sim._wait_for_participants()  # (what `Simulator.run` does each tick in lockstep)
                sim.advance()
        wall_s = time.perf_counter() - started
        sim.flush()
    finally:
        sim.physics.close()
        bus.close()
    done = ticks // PERIOD_TICKS * PERIOD_TICKS
    return {"ticks": done, "tick_us": wall_s / done * 1e6, "physics_us": physics_s[0] / done * 1e6,
            "digest": digest.hexdigest()[:16]}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m services.nodes.sim.tick_cost")
    parser.add_argument("--ticks", type=int, default=3000)
    parser.add_argument("--noisy", action="store_true", help="encoder counts, slip and motor noise (seeded)")
    args = parser.parse_args(argv)
    realism = Realism(seed=3, encoder_counts=4096, slip_left=1e-4, slip_right=1e-4, motor_noise=0.01) \
        if args.noisy else Realism()
    print(json.dumps(measure(args.ticks, realism)))


if __name__ == "__main__":
    main()
