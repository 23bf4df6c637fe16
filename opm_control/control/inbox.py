"""Measurements handed to the estimator in the order they were taken, not received.

The controller's inputs come by different paths: the pose straight from the localisation,
the IMU, wheel speeds and steering angle through the CAN bridge's 100 Hz publishing, so a
measurement can arrive after a newer one of another kind (measured in the closed loop on
simulated time: every IMU reading came one bridge tick after the pose of the same instant).
The estimator integrates each input from the previous one's time, so it needs them in stamp
order: the buffer holds them for ``window_s`` and releases them sorted (robot_localization
keeps a history for the same reason). A reading older than one already released is late: it
is dropped and counted (fed, it would be integrated over an interval already past: measured,
a burst of late IMU readings as the CAN bridge started skewed the heading by 0.005 rad at
rest).
"""
from __future__ import annotations

import heapq
import itertools
from typing import Any, Callable


class ReorderBuffer:
    def __init__(self, window_s: float):
        if not window_s >= 0.0:
            raise ValueError(f"window_s: must be >= 0, got {window_s}")
        self.window_s = float(window_s)
        self._heap: list[tuple[float, int, Callable[..., Any], tuple]] = []
        self._seq = itertools.count()      # ties keep the order of arrival
        self._released_t = float("-inf")
        self.late = 0                      # dropped: older than a reading released
        self.released = 0

    def __len__(self) -> int:
        return len(self._heap)

    def push(self, t: float, fn: Callable[..., Any], *args: Any) -> None:
        """Hold fn(t, *args) until release() passes t + window_s."""
        heapq.heappush(self._heap, (float(t), next(self._seq), fn, args))

    def release(self, now: float) -> int:
        """Call, in stamp order, everything stamped at or before now - window_s (except what is
        late); returns how many were called."""
        horizon = now - self.window_s
        n = 0
        heap = self._heap
        while heap and heap[0][0] <= horizon:
            t, _, fn, args = heapq.heappop(heap)
            if t < self._released_t:
                self.late += 1
                continue
            self._released_t = t
            fn(t, *args)
            n += 1
        self.released += n
        return n
