"""Odometry accuracy on one joint-state stream of a ten-lap mission of a robot whose true
geometry is not the nominal one (services/nodes/sim/bare_loop.py): the seed's method
(Euler on wheel velocities sampled by a 20 Hz timer) against ours (exact arc on encoder
positions, the geometry calibrated by least squares)."""

from __future__ import annotations

import msgspec

from services.tools.bench.meshes import bare_loop


class Geometry(msgspec.Struct):
    radius_left: float
    radius_right: float
    separation: float


class MethodError(msgspec.Struct):
    end_error_m: float
    heading_error_rad: float
    error_per_m: float


class OdometryAccuracy(msgspec.Struct):
    laps: int
    path_m: float
    ticks: int
    true_robot: Geometry
    calibrated: Geometry
    methods: dict[str, MethodError]
    ratio: float  # the seed's end error over ours


def measure(laps: int) -> OdometryAccuracy:
    return msgspec.json.decode(bare_loop("accuracy", f"--laps={laps}"), type=OdometryAccuracy)


def print_odometry(o: OdometryAccuracy) -> None:
    t = o.true_robot
    print(f"\nodometry on one {o.laps}-lap joint-state stream ({o.path_m:.1f} m) of a robot with true "
          f"r_L {t.radius_left}, r_R {t.radius_right}, b {t.separation} m")
    for name, row in o.methods.items():
        print(f"  {name:<44} end error {row.end_error_m:.4f} m, heading {row.heading_error_rad:.4f} rad, "
              f"{row.error_per_m * 1000:.3f} mm per m")
    print(f"  ratio (seed / wheelmesh end error): {o.ratio:.1f}x")
