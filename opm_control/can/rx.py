"""Receive checks: checksum, rolling counter and timing, per message, with counts.

Pure logic with explicit time: ``now`` is passed in (sim or wall clock, the caller's choice).
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Iterable, Mapping

from .checksum import counter_step
from .records import DecodeErrorReason, DecodeResult, Decoded, Kind


class RxEvent(str, Enum):
    OK = "ok"
    LATE = "late"                      # arrived more than the message's timeout after the last
    COUNTER_SKIP = "counter_skip"      # counter jumped: frames were lost
    COUNTER_REPEAT = "counter_repeat"  # same counter again: stale sender
    BAD_CHECKSUM = "bad_checksum"
    BAD_FRAME = "bad_frame"            # wrong length or undecodable

    def __str__(self) -> str:
        return self.value


#: Events that make a frame's content unusable.
REJECTING = frozenset({RxEvent.COUNTER_REPEAT, RxEvent.BAD_CHECKSUM, RxEvent.BAD_FRAME})
#: Events that count towards a run of bad frames.
BAD = frozenset({RxEvent.COUNTER_SKIP, RxEvent.COUNTER_REPEAT, RxEvent.BAD_CHECKSUM,
                 RxEvent.BAD_FRAME})


@dataclass(frozen=True)
class RxVerdict:
    kind: Kind
    events: frozenset          # of RxEvent; {OK} for a clean frame
    accepted: bool             # content may be used
    missed: int = 0            # frames lost according to the counter

    @property
    def ok(self) -> bool:
        return self.events == frozenset({RxEvent.OK})


class RxChecker:
    """Checks of one received message. ``check`` classifies each decode result of that
    message; ``timed_out(now)`` says whether no accepted frame came within the timeout
    (true before the first one)."""

    def __init__(self, kind: Kind, timeout_s: float, counter_bits: int = 4):
        if not timeout_s > 0:
            raise ValueError("timeout_s must be > 0")
        self.kind = kind
        self.timeout_s = float(timeout_s)
        self.counter_bits = int(counter_bits)
        self.counts: dict[RxEvent, int] = {e: 0 for e in RxEvent}
        self.frames = 0
        self.missed = 0
        self.bad_run = 0                       # consecutive bad frames (see BAD)
        self.last_counter: int | None = None
        self._rejected_since_good = 0          # bad-checksum / bad frames since the last decoded
        self.last_arrival: float | None = None  # any frame of this message
        self.last_accepted: float | None = None

    def reset(self) -> None:
        self.__init__(self.kind, self.timeout_s, self.counter_bits)  # type: ignore[misc]

    def check(self, result: DecodeResult, now: float | None = None) -> RxVerdict:
        t = float(result.timestamp if now is None else now)
        events: set[RxEvent] = set()
        missed = 0
        self.frames += 1
        if self.last_arrival is not None and t - self.last_arrival > self.timeout_s:
            events.add(RxEvent.LATE)
        self.last_arrival = t
        if isinstance(result, Decoded):
            if self.last_counter is not None:
                step = counter_step(self.last_counter, result.counter, self.counter_bits)
                if step == 0:
                    events.add(RxEvent.COUNTER_REPEAT)
                elif step != 1:
                    missed = step - 1
                    # frames already rejected (and counted) as bad explain part of the gap;
                    # only frames lost on top of them are a skip
                    if missed > self._rejected_since_good:
                        events.add(RxEvent.COUNTER_SKIP)
            self.last_counter = result.counter
            self._rejected_since_good = 0
        elif result.reason is DecodeErrorReason.BAD_CHECKSUM:
            events.add(RxEvent.BAD_CHECKSUM)   # its counter cannot be trusted: keep the last
            self._rejected_since_good += 1
        else:
            events.add(RxEvent.BAD_FRAME)
            self._rejected_since_good += 1
        if not events:
            events.add(RxEvent.OK)
        for e in events:
            self.counts[e] += 1
        self.missed += missed
        self.bad_run = self.bad_run + 1 if events & BAD else 0
        accepted = not (events & REJECTING)
        if accepted:
            self.last_accepted = t
        return RxVerdict(self.kind, frozenset(events), accepted, missed)

    def timed_out(self, now: float) -> bool:
        return self.last_accepted is None or now - self.last_accepted > self.timeout_s

    def age(self, now: float) -> float:
        return float("inf") if self.last_accepted is None else now - self.last_accepted

    def stats(self) -> dict[str, int]:
        out = {str(e): n for e, n in self.counts.items()}
        out.update(frames=self.frames, missed=self.missed, bad_run=self.bad_run)
        return out


class RxMonitor:
    """One RxChecker per message kind. Frames of other ids count as ``unknown``."""

    def __init__(self, timeouts: Mapping[Kind, float], counter_bits: Mapping[Kind, int]
                 | None = None):
        self.checkers: dict[Kind, RxChecker] = {
            k: RxChecker(k, t, (counter_bits or {}).get(k, 4)) for k, t in timeouts.items()}
        self.unknown = 0

    @classmethod
    def for_codec(cls, codec, kinds: Iterable[Kind]) -> "RxMonitor":
        kinds = tuple(kinds)
        return cls({k: codec.timeout_s(k) for k in kinds},
                   {k: codec.counter_bits(k) for k in kinds})

    def feed(self, result: DecodeResult, now: float | None = None) -> RxVerdict | None:
        """Check one decode result; None for a frame of no monitored message."""
        kind = result.kind
        if kind is None or kind not in self.checkers:
            self.unknown += 1
            return None
        return self.checkers[kind].check(result, now)

    @property
    def bad_run(self) -> int:
        """Longest current run of bad frames over the monitored messages."""
        return max((c.bad_run for c in self.checkers.values()), default=0)

    def timed_out(self, now: float) -> tuple[Kind, ...]:
        return tuple(k for k, c in self.checkers.items() if c.timed_out(now))

    def stats(self) -> dict[str, dict[str, int]]:
        out = {str(k): c.stats() for k, c in self.checkers.items()}
        out["unknown"] = {"frames": self.unknown}
        return out
