"""The robot's *true* geometry and physical constants: only the simulator reads this."""

from __future__ import annotations

from dataclasses import dataclass, field

from shared.contract.params import NOMINAL_RADIUS, NOMINAL_SEPARATION


@dataclass(frozen=True)
class TrueRobot:
    radius_left: float = NOMINAL_RADIUS
    radius_right: float = NOMINAL_RADIUS
    separation: float = NOMINAL_SEPARATION
    # N m per wheel motor. Measured on the square of 4 x (90 deg, 2.5 m): up to 0.15 N m
    # the wheels never slip (odometry within 0.3 mm of truth); from 0.2 N m on the
    # start-up impulse makes them slip and odometry drifts by centimetres per lap.
    wheel_torque_limit: float = 0.1
    wheel_friction: float = 1.0
    chassis_mass: float = 2.0  # kg
    wheel_mass: float = 0.2  # kg
    joints: tuple[str, str] = field(default=("left_wheel_joint", "right_wheel_joint"))

    def validate(self) -> None:
        for name in ("radius_left", "radius_right", "separation", "wheel_torque_limit"):
            value = getattr(self, name)
            if not value > 0.0:
                raise ValueError(f"{name} must be positive, got {value}")
        if abs(self.radius_left - self.radius_right) > 0.5 * min(self.radius_left, self.radius_right):
            raise ValueError("wheel radii differ by more than half: not a robot that drives")
