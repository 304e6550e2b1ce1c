"""Fleet cost: one lap of 1, 2, 4 and 8 robots in one world (the open floor, a lane per
robot: the course has room for four), lockstep as fast as possible, the recorders off:
wall time, real-time factor and CPU per robot-tick of each kind of service."""

from __future__ import annotations

import tempfile
from pathlib import Path

import msgspec

from services.tools.bench.meshes import CONTROL_HZ, run_on_a_mesh
from services.tools.fleet_mission import FleetMission
from services.tools.supervision import MeshOptions
from shared.mesh.session import free_port


class FleetRun(msgspec.Struct):
    robots: int
    sim_time_s: float
    wall_s: float
    realtime_factor: float
    ticks: int
    cpu_us_per_robot_tick: dict[str, float]  # by role (sim, odometry, controller, ...)
    cpu_us_per_robot_tick_total: float
    worst_odom_error_m: float


def measure(robots: int, *, placement: bool = False) -> FleetRun:
    names = [f"r{index}" for index in range(1, robots + 1)]
    options = MeshOptions(robot=names[0], robots=names if robots > 1 else [], world="open",
                          endpoint=f"tcp/127.0.0.1:{free_port()}", run_dir=Path(tempfile.mkdtemp(
                              prefix="wheelmesh-bench-fleet-")), realtime_factor=0.0, record=False,
                          placement=placement)
    fleet, cpu, roles = run_on_a_mesh(
        options, lambda mesh: FleetMission(mesh.bus, mesh.fleet, progress=lambda _line: None).run(1),
        lambda mesh, _fleet: {name: role for name, (_keys, role) in mesh.roles.items()})
    ticks = round(fleet.sim_time_s * CONTROL_HZ)
    per_role: dict[str, float] = {}
    for name, used in cpu.items():
        per_role[roles[name]] = per_role.get(roles[name], 0.0) + used
    robot_ticks = ticks * robots
    run = FleetRun(robots=robots, sim_time_s=fleet.sim_time_s, wall_s=fleet.wall_time_s,
                   realtime_factor=fleet.realtime_factor, ticks=ticks,
                   cpu_us_per_robot_tick={role: used / robot_ticks * 1e6 for role, used in per_role.items()},
                   cpu_us_per_robot_tick_total=sum(per_role.values()) / robot_ticks * 1e6,
                   worst_odom_error_m=max(summary.closure.odom_error_m for summary in fleet.robots.values()))
    print(f"  {robots} robot(s), 1 lap: {fleet.wall_time_s:.1f} s (x{fleet.realtime_factor:.1f} real time)", flush=True)
    return run


def print_fleet(runs: list[FleetRun]) -> None:
    print("\nfleet cost: one lap per robot in one world (open floor, lanes), lockstep, recorders off")
    print(f"{'robots':>7}{'wall s':>8}{'x real':>8}{'wall/robot':>11}{'cpu us/robot-tick':>19}  by service")
    one = runs[0].wall_s / runs[0].robots if runs else 1.0
    for r in runs:
        roles = ", ".join(f"{role} {us:.0f}" for role, us in r.cpu_us_per_robot_tick.items())
        per_robot = r.wall_s / r.robots / one
        print(f"{r.robots:>7}{r.wall_s:>8.1f}{r.realtime_factor:>8.1f}{per_robot:>10.2f}x"
              f"{r.cpu_us_per_robot_tick_total:>19.0f}  {roles}")
