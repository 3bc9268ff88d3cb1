"""The supervisor's inbox: what Zenoh's threads hand its loop, bounded under any flood.

Two lanes, each a bounded deque that drops its oldest entry when full and counts
what it dropped: e-stops and liveliness changes (few, and the ones that must get
through) and data (proposals, grids, scans, odometry). The loop always takes the
priority lane first, so a flood of data (or of e-stop messages) can neither grow
the supervisor's memory without bound nor hold an e-stop behind it.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Generic, TypeVar

__all__ = ["Inbox"]

_T = TypeVar("_T")


class Inbox(Generic[_T]):
    """Bounded two-lane queue, drop-oldest per lane (see the module doc).

    Args:
        data_capacity: entries the data lane holds.
        priority_capacity: entries the priority lane holds.
    """

    def __init__(self, *, data_capacity: int, priority_capacity: int) -> None:
        if data_capacity < 1 or priority_capacity < 1:
            raise ValueError(
                f"capacities must be >= 1, got {data_capacity} and {priority_capacity}"
            )
        self._data: deque[_T] = deque(maxlen=data_capacity)
        self._priority: deque[_T] = deque(maxlen=priority_capacity)
        self._cond = threading.Condition()
        self.dropped_data = 0
        self.dropped_priority = 0

    def put(self, item: _T, *, priority: bool = False) -> None:
        """Add an item (never blocks); a full lane drops its oldest entry."""
        with self._cond:
            lane = self._priority if priority else self._data
            if len(lane) == lane.maxlen:
                if priority:
                    self.dropped_priority += 1
                else:
                    self.dropped_data += 1
            lane.append(item)
            self._cond.notify()

    def get(self, *, timeout_s: float) -> _T | None:
        """The oldest priority item, else the oldest data item; None after ``timeout_s``."""
        deadline = time.monotonic() + max(0.0, timeout_s)
        with self._cond:
            while not self._priority and not self._data:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._cond.wait(remaining)
            return self._priority.popleft() if self._priority else self._data.popleft()

    def __len__(self) -> int:
        with self._cond:
            return len(self._priority) + len(self._data)
