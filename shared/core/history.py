"""The recent values of one stream, looked up by the sim stamp they belong to."""

from __future__ import annotations

from collections import OrderedDict
from typing import Generic, TypeVar

DEFAULT_DEPTH = 2000  # 33 s of sim time at 60 Hz

T = TypeVar("T")


class StampedHistory(Generic[T]):
    def __init__(self, depth: int = DEFAULT_DEPTH):
        self.depth = depth
        self.values: OrderedDict[int, T] = OrderedDict()

    def add(self, stamp_ns: int, value: T) -> None:
        self.values[stamp_ns] = value
        if len(self.values) > self.depth:
            self.values.popitem(last=False)

    def __contains__(self, stamp_ns: int) -> bool:
        return stamp_ns in self.values

    def __getitem__(self, stamp_ns: int) -> T:
        return self.values[stamp_ns]

    @property
    def latest_stamp(self) -> int | None:
        return next(reversed(self.values)) if self.values else None

    def at_or_before(self, stamp_ns: int) -> T | None:
        exact = self.values.get(stamp_ns)
        if exact is not None:
            return exact
        for stamp in reversed(self.values):
            if stamp <= stamp_ns:
                return self.values[stamp]
        return None
