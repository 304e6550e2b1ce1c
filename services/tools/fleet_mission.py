"""The boxes mission for several robots in one world (`wheelmesh demo --robots N`).

Each robot starts at its own corner of the course (shared/contract/course.py
`start_poses`; lanes side by side on the open floor) and drives the seed's laps from
there, all of them the same way round. Set-up happens in one held tick of the shared
lockstep clock, in a fixed order, so two runs are the same to the bit: a fresh world
(every robot at its start, every encoder at zero), each robot placed, each odometry
reset to its robot's start, each controller given its goals. Then one `BoxesMission`
per robot follows its robot to the end, each on a thread of its own (they wait on their
own controllers' status, so one robot's restarted controller does not hold the others'
figures), and the figures are per robot.
"""

from __future__ import annotations

import sys
import time
from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait

from services.tools.boxes_mission import BoxesMission, MissionPlan, MissionStart, print_report
from shared.contract.course import start_poses
from shared.contract.keys import Keys
from shared.contract.messages import SimInfo
from shared.contract.summary import FleetSummary, MissionSummary
from shared.mesh.bus import Bus
from shared.mesh.lockstep import LockstepHold
from shared.mesh.session import Interrupted


class FleetMission:
    """The laps of every robot in `fleet` over `bus`; it stops waiting as soon as `bus.stop` is set."""

    def __init__(self, bus: Bus, fleet: list[Keys], *, progress=lambda line: print(line, file=sys.stderr, flush=True)):
        self.bus = bus
        self.fleet = fleet
        self.progress = progress

    def run(self, laps: int, *, timeout: float | None = None, ready_timeout: float = 60.0) -> FleetSummary | None:
        """Every robot's figures; None if `bus.stop` was set first."""
        try:
            info = self.bus.request_when_answering(self.fleet[0].sim_info, None, SimInfo, timeout=ready_timeout)
            missions = [BoxesMission(self.bus, keys, start=start,
                                     progress=lambda line, name=keys.robot: self.progress(f"{name}: {line}"))
                        for keys, start in zip(self.fleet, start_poses(info.world, len(self.fleet)), strict=True)]
            plans = [mission.prepare(laps, timeout, ready_timeout) for mission in missions]
            # One robot's hold holds the world: the barrier covers every robot's participants.
            with LockstepHold(self.bus, self.fleet[0], "mission") as now_ns:
                world_ns = missions[0].place(plans[0], now_ns, fresh_world=True)
                for mission, plan in zip(missions[1:], plans[1:], strict=True):
                    mission.place(plan, world_ns, fresh_world=False)
                starts = [mission.hand_goals(plan, world_ns) for mission, plan in zip(missions, plans, strict=True)]
            wall_start = time.monotonic()
            summaries = self._drive_all(missions, plans, starts)
        except Interrupted as exc:
            self.progress(str(exc))
            return None
        wall = time.monotonic() - wall_start
        sim = max(summary.sim_time_s for summary in summaries)
        return FleetSummary(robots={summary.robot: summary for summary in summaries}, sim_time_s=sim,
                            wall_time_s=wall, realtime_factor=sim / wall if wall > 0 else None)

    def _drive_all(self, missions: list[BoxesMission], plans: list[MissionPlan],
                   starts: list[MissionStart]) -> list[MissionSummary]:
        """Each robot's `drive` on its own thread; the first failure stops the others
        (through the bus's stop) and is raised."""
        with ThreadPoolExecutor(max_workers=len(missions), thread_name_prefix="robot") as pool:
            futures = [pool.submit(mission.drive, plan, started)
                       for mission, plan, started in zip(missions, plans, starts, strict=True)]
            wait(futures, return_when=FIRST_EXCEPTION)
            failures = [f.exception() for f in futures if f.done() and f.exception() is not None
                        and not isinstance(f.exception(), Interrupted)]
            if failures:
                self.bus.stop.set()
        if failures:
            raise failures[0]
        for future in futures:
            if future.exception() is not None:
                raise future.exception()  # Interrupted: the user stopped us
        return [future.result() for future in futures]


def print_fleet_report(fleet: FleetSummary) -> None:
    """Table 3 and the per-lap figures of each robot, then the run's pace."""
    for summary in fleet.robots.values():
        print_report(summary, name_robot=True)
    rtf = fleet.realtime_factor
    print(f"\n{len(fleet.robots)} robots: {fleet.sim_time_s:.1f} s of sim time in {fleet.wall_time_s:.1f} s of wall "
          f"time (x{rtf:.1f} real time)")
