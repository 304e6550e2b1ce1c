"""Key expressions: every key of the mesh lives under `wheelmesh/<robot>/`."""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "wheelmesh"
DEFAULT_ROBOT = "diffbot"
_CHUNK = re.compile(r"^[A-Za-z0-9_.-]+$")


MAX_ROBOTS = 16
# Lockstep participants that may only hold time still (a mission setting a run up): a
# promise of theirs that carries wheel rates is refused whole.
HOLDING_ONLY_PARTICIPANTS = ("mission",)


def robot_names(spec: str | None, base: str = DEFAULT_ROBOT) -> list[str]:
    """The robots of `--robots`: a count N (`<base>1` ... `<base>N`; 1 is `base` alone) or
    names `a,b,c`; None is `base` alone. Raises ValueError with a one-line reason."""
    if spec is None:
        names = [base]
    elif spec.strip().isdigit():
        count = int(spec)
        if not 1 <= count <= MAX_ROBOTS:
            raise ValueError(f"--robots {spec}: between 1 and {MAX_ROBOTS} robots")
        names = [base] if count == 1 else [f"{base}{index}" for index in range(1, count + 1)]
    else:
        names = [name.strip() for name in spec.split(",")]
        if len(set(names)) != len(names):
            raise ValueError(f"--robots {spec!r}: a robot is named twice")
        if not 1 <= len(names) <= MAX_ROBOTS:
            raise ValueError(f"--robots {spec!r}: between 1 and {MAX_ROBOTS} robots")
    for name in names:
        Keys(name)  # one key chunk each
    return names


@dataclass(frozen=True)
class Keys:
    """All key expressions of one robot. Build once per service: `Keys(args.robot)`."""

    robot: str = DEFAULT_ROBOT

    def __post_init__(self) -> None:
        if not _CHUNK.match(self.robot):
            raise ValueError(
                f"robot name {self.robot!r} must be one key chunk of letters, digits, '_', '.' or '-'"
            )

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.robot}"

    def _key(self, suffix: str) -> str:
        return f"{self.prefix}/{suffix}"

    # streams
    @property
    def everything(self) -> str:
        return self._key("**")

    @property
    def clock(self) -> str:
        return self._key("clock")

    @property
    def state(self) -> str:
        return self._key("state")

    @property
    def odom_batch(self) -> str:
        return self._key("odom/batch")

    def estimate_batch(self, name: str) -> str:
        """An estimator of your own's rows (examples/euler_estimator.py)."""
        return self._key(f"estimate/{name}/batch")

    @property
    def joint_states(self) -> str:
        return self._key("joint_states")

    @property
    def ground_truth(self) -> str:
        return self._key("ground_truth")

    @property
    def cmd_wheels(self) -> str:
        return self._key("cmd/wheels")

    @property
    def odom(self) -> str:
        return self._key("odom")

    @property
    def tf_odom_base_link(self) -> str:
        return self._key("tf/odom/base_link")

    @property
    def controller_status(self) -> str:
        return self._key("controller/status")

    @property
    def marker_added(self) -> str:
        return self._key("markers/added")

    # queryables
    @property
    def sim_info(self) -> str:
        return self._key("sim/info")

    @property
    def sim_reset(self) -> str:
        return self._key("sim/reset")

    @property
    def odom_reset(self) -> str:
        return self._key("odom/reset")

    @property
    def odom_pose(self) -> str:
        return self._key("odom/pose")

    @property
    def sim_history(self) -> str:
        return self._key("sim/history")

    @property
    def odom_resume(self) -> str:
        return self._key("odom/resume")

    @property
    def odom_history(self) -> str:
        return self._key("odom/history")

    @property
    def markers(self) -> str:
        return self._key("markers")

    @property
    def markers_mark(self) -> str:
        return self._key("markers/mark")

    @property
    def controller_goals(self) -> str:
        return self._key("controller/goals")

    def stats(self, service: str) -> str:
        return self._key(f"{service}/stats")

    # lockstep: under a verbatim chunk (`@`), which `**` does not match, so that the
    # per-tick protocol traffic does not reach every `wheelmesh/<robot>/**` subscriber.
    @property
    def lockstep_participants(self) -> str:
        return self._key("@lockstep/participants/*")

    def lockstep_participant(self, name: str) -> str:
        return self._key(f"@lockstep/participants/{name}")

    # the running simulator: a liveliness token per sim run (its epoch)
    @property
    def sims(self) -> str:
        return self._key("sim/alive/*")

    def sim_alive(self, epoch: int) -> str:
        return self._key(f"sim/alive/{epoch}")

    @property
    def lockstep_state(self) -> str:
        """The rows a closed loop asked to be woken for, at once (before their `state` batch)."""
        return self._key("@lockstep/state")

    @property
    def lockstep_odom(self) -> str:
        """The odometry of `lockstep_state`'s rows, at once (before their `odom/batch`)."""
        return self._key("@lockstep/odom")

    @property
    def lockstep_horizons(self) -> str:
        return self._key("@lockstep/horizon/*")

    def lockstep_horizon(self, name: str) -> str:
        return self._key(f"@lockstep/horizon/{name}")
