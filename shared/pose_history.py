"""The recent poses of one stream, looked up by the sim stamp they belong to."""

from __future__ import annotations

from collections import OrderedDict

from shared.messages import Pose2D

DEFAULT_DEPTH = 2000  # 33 s of sim time at 60 Hz


class PoseHistory:
    def __init__(self, depth: int = DEFAULT_DEPTH):
        self.depth = depth
        self.poses: OrderedDict[int, Pose2D] = OrderedDict()

    def add(self, stamp_ns: int, x: float, y: float, theta: float) -> None:
        self.poses[stamp_ns] = Pose2D(x=x, y=y, theta=theta)
        if len(self.poses) > self.depth:
            self.poses.popitem(last=False)

    def __contains__(self, stamp_ns: int) -> bool:
        return stamp_ns in self.poses

    @property
    def latest_stamp(self) -> int | None:
        return next(reversed(self.poses)) if self.poses else None

    def at_or_before(self, stamp_ns: int) -> Pose2D | None:
        exact = self.poses.get(stamp_ns)
        if exact is not None:
            return exact
        for stamp in reversed(self.poses):
            if stamp <= stamp_ns:
                return self.poses[stamp]
        return None
