"""Security's cost: the same laps on a plain mesh and on a secure one (`--secure`: mutual
TLS, every service a client of the sim's router, the access rules checked there)."""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import msgspec

from services.tools.bench.meshes import mission_on_a_mesh, per_tick_us, ticks_of
from shared.contract.messages import Pose2D


class FinalPoses(msgspec.Struct):
    true: Pose2D
    odom: Pose2D  # (not the stamp: it depends on the start)


class MeshRun(msgspec.Struct):
    wall_s: float
    ticks: int
    cpu_us_per_tick: dict[str, float]
    final: FinalPoses


class SecureAgainstPlain(msgspec.Struct):
    laps: int
    plain: MeshRun
    secure: MeshRun
    ratio: float
    same_final_poses: bool


def measure(laps: int, secrets: Path | None, *, placement: bool) -> SecureAgainstPlain:
    """The laps on a plain mesh, then on a secure one; with the secrets in `secrets`, else
    with new ones made for the run."""
    made = secrets is None
    if made:
        secrets = Path(tempfile.mkdtemp(prefix="wheelmesh-bench-secrets-"))
        init = subprocess.run([sys.executable, "-m", "services.cli", "secure", "init", str(secrets), "--force"],
                              capture_output=True, text=True, timeout=120)
        if init.returncode != 0:
            raise RuntimeError(f"wheelmesh secure init: {init.stderr.strip()}")
    runs = {}
    try:
        for name, secure in (("plain", None), ("secure", str(secrets))):
            summary, cpu, _ = mission_on_a_mesh(laps, secure=secure, placement=placement)
            ticks = ticks_of(summary)
            runs[name] = MeshRun(wall_s=summary.wall_time_s, ticks=ticks, cpu_us_per_tick=per_tick_us(cpu, ticks),
                                 final=FinalPoses(true=summary.final.true, odom=summary.final.odom))
            print(f"  {name} {laps} lap(s): {summary.wall_time_s:.1f} s", flush=True)
    finally:
        if made:
            shutil.rmtree(secrets, ignore_errors=True)
    plain, secure = runs["plain"], runs["secure"]
    return SecureAgainstPlain(laps=laps, plain=plain, secure=secure, ratio=secure.wall_s / plain.wall_s,
                              same_final_poses=secure.final == plain.final)


def print_secure(s: SecureAgainstPlain) -> None:
    print(f"\nsecure mesh (mutual TLS, access rules at the router) against the plain one, {s.laps} lap(s)")
    for name, run in (("plain", s.plain), ("secure", s.secure)):
        cpu = ", ".join(f"{service} {us:.0f}" for service, us in run.cpu_us_per_tick.items())
        print(f"  {name:<7}{run.wall_s:>7.1f} s   cpu us/tick: {cpu}")
    print(f"  ratio {s.ratio:.2f}x; final poses identical: {'yes' if s.same_final_poses else 'NO'}")
