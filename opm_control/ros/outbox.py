"""Publications handed from a loop with a deadline to a thread of their own.

A DDS publish is not bounded in time: Fast DDS's write() can wait while the participant takes
in a newly discovered one. Measured here with py-spy: mock_vehicle's 200 Hz model loop held
320 ms in one `publish()` of /sim/ground_truth, 0.8 s after can_bridge's participant joined
(Fast-DDS#3566 and rmw_fastrtps#741 report stalls and spikes when peers join). In the model
loop such a stall silenced the car's CAN feedback, and an engaged bridge disengaged for
feedback_timeout (docs/architecture.md "Timing"). On the wall clock the loops therefore only post what they
publish (a callable that builds the message and publishes it); the outbox's thread runs the
posts in order. A publish that stalls holds the thread, not the loop: the posts queue up to
``depth`` and then the oldest is dropped and counted (a sample of a stream superseded by a newer
one). The longest publish and the drops are reported in the node's /diagnostics.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from typing import Callable

#: Posts held while the thread is stuck before the oldest is dropped (a 100 Hz loop posting
#: four messages a tick: about 0.15 s).
DEPTH = 64


class Outbox:
    def __init__(self, name: str, depth: int = DEPTH,
                 on_error: Callable[[Exception], None] | None = None) -> None:
        self._posts: deque = deque()
        self._depth = depth
        self._cv = threading.Condition()
        self._closed = False
        self._on_error = on_error
        self.posted = 0
        self.dropped = 0
        self.longest_s = 0.0          # the longest single post (a publish that stalled)
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def post(self, fn: Callable, *args) -> None:
        """Run fn(*args) on the outbox's thread, after what was posted before; never waits."""
        with self._cv:
            if len(self._posts) >= self._depth:
                self._posts.popleft()
                self.dropped += 1
            self._posts.append((fn, args))
            self.posted += 1
            self._cv.notify()

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._posts and not self._closed:
                    self._cv.wait()
                if not self._posts:
                    return                           # closed and drained
                fn, args = self._posts.popleft()
            t0 = time.monotonic()
            try:
                fn(*args)
            except Exception as exc:       # a failed publish (shutting down): say, go on
                if self._on_error is not None:
                    self._on_error(exc)
            took = time.monotonic() - t0
            if took > self.longest_s:
                self.longest_s = took

    def report(self) -> dict:
        return dict(outbox_posted=self.posted, outbox_dropped=self.dropped,
                    outbox_longest_ms=round(self.longest_s * 1e3, 3))

    def close(self, timeout: float = 1.0) -> None:
        """Run what is posted (for up to timeout s), then end the thread."""
        with self._cv:
            self._closed = True
            self._cv.notify()
        self._thread.join(timeout)
