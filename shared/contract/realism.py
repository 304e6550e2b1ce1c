"""How imperfect a simulated robot is told to be: the parameters of the sim's noise model
(`wheelmesh sim --realism PRESET|FILE.toml` and its flags), the named presets, loading.
What they do: services/nodes/sim/realism.py. The estimators may read these (a bench tells
the odometry the preset's slip); the true geometry stays the sim's secret.
"""

from __future__ import annotations

import math
from pathlib import Path

import msgspec


class Realism(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    encoder_counts: int = 0  # per wheel revolution; 0: exact angles
    slip: float = 0.0  # m^2 per m rolled: the variance of a wheel's measured travel grows by this per metre
    motor_noise: float = 0.0  # relative standard deviation of a motor's rate, per tick
    floor_patches: bool = False  # the course's patches of other friction (shared/contract/course.py)
    bump: float = 0.0  # m: the height of a bump across the course's last leg; 0: none
    seed: int = 0

    def validate(self) -> None:
        if not 0 <= self.encoder_counts <= 1 << 24:
            raise ValueError(f"encoder_counts must be between 0 and {1 << 24}, got {self.encoder_counts}")
        for name in ("slip", "motor_noise"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value <= 1.0):
                raise ValueError(f"{name} must be a finite value between 0 and 1, got {value}")
        if not (math.isfinite(self.bump) and 0.0 <= self.bump <= MAX_BUMP_M):
            raise ValueError(f"bump must be between 0 and {MAX_BUMP_M:g} m, got {self.bump}")
        if not 0 <= self.seed < 1 << 63:
            raise ValueError(f"seed must be between 0 and 2^63 - 1, got {self.seed}")

    @property
    def ideal(self) -> bool:
        """Encoders that report exactly what the wheels did (the floor aside)."""
        return self.encoder_counts == 0 and self.slip == 0.0 and self.motor_noise == 0.0


MAX_BUMP_M = 0.02  # a 5 cm wheel still rolls over it under the motors' torque limit


# Named presets. `lab`: a well-built robot on a clean floor (a 4096-count encoder; the
# slip alone makes a heading random walk worth about 0.1 % of the path over ten laps);
# `rough`: a cheap one on a worn floor (about 1 %) with slippery patches and a 5 mm bump.
PRESETS: dict[str, Realism] = {
    "ideal": Realism(),
    "lab": Realism(encoder_counts=4096, slip=1e-9, motor_noise=0.01),
    "rough": Realism(encoder_counts=512, slip=1e-7, motor_noise=0.05, floor_patches=True, bump=0.005),
}


def load_realism(name_or_file: str) -> Realism:
    """A preset by name, or a TOML file of Realism's fields (the rest from `ideal`)."""
    if name_or_file in PRESETS:
        return PRESETS[name_or_file]
    path = Path(name_or_file)
    if not path.is_file():
        raise ValueError(f"--realism {name_or_file!r}: neither a preset ({', '.join(PRESETS)}) nor a file")
    try:
        realism = msgspec.toml.decode(path.read_bytes(), type=Realism)
    except (msgspec.DecodeError, msgspec.ValidationError) as exc:
        raise ValueError(f"--realism {path}: {exc}") from exc
    realism.validate()
    return realism
