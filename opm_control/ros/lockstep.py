"""Simulated time in lockstep: the one home of the clock that mock_vehicle owns and can_bridge
follows (docs/architecture.md, "Time").

- The owner (mock_vehicle with publish_clock and lockstep) publishes each /clock instant and
  then waits, on the wall clock, until each peer has answered it: the bridge with its command
  frame of the slot, the controller with a command stamped within its period of the instant
  (LockstepOwner). Simulated time moves on only as fast as the stack keeps up.
- A follower (can_bridge on use_sim_time) takes /clock on a helper node spun in a thread of
  its own, so however busy the node's executor is, its send loop and its frame stamps follow
  the simulated time (ClockFollower); the send loop ticks every slot of simulated time once
  (SlotPacer) and waits for news of its peers with wait_while.

ClockHistory, SlotPacer, LockstepOwner and wait_while need no ROS graph and are tested on
their own (test/test_lockstep.py); ClockFollower is the one part that takes ROS messages.
"""
from __future__ import annotations

import math
import threading
import time
from collections import deque
from typing import Callable, Iterable

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.time import Time
from rosgraph_msgs.msg import Clock

from .convert import time_from_msg

#: s: simulated instants closer than this are the same instant (the slot times are sums of
#: the period, /clock's sums of the model step: equal instants differ in the last bits).
SIM_TIME_EPS = 1e-6
#: /clock messages a follower remembers to stamp frames by their arrival (100 Hz: 0.64 s).
CLOCK_HISTORY = 64
#: Slots of simulated time a follower's loop still fills after /clock jumped over them.
SIM_CATCH_UP = 5
#: A /clock this far (s) behind the newest is a reset, not a reordering.
CLOCK_RESET_S = 1.0
#: The owner's waits (wall-clock s): /clock is published again after 3 times the usual answer
#: time (a running mean) at the least LOCKSTEP_REPEAT_S, each next repeat after twice the last
#: interval, at the most LOCKSTEP_REPEAT_MAX_S (a repeat goes to every subscriber of /clock,
#: six in the closed loop; in the emulated vcan0 VM answers take 0.1-0.5 s, and a repeat every
#: 50 ms was most of the DDS traffic).
LOCKSTEP_REPEAT_S = 0.05
LOCKSTEP_REPEAT_MAX_S = 1.0
#: While a peer the owner expects has not shown itself: wall-clock s per /clock step (the
#: simulated time creeps, at 0.1 x real time with /clock at 100 Hz).
LOCKSTEP_CREEP_S = 0.1
#: The owner's peers: the bridge answers with a command frame, the controller with a command.
PEERS = ("can_bridge", "controller")


class ClockHistory:
    """The newest simulated time and the wall-clock instants at which the latest ones came."""

    def __init__(self, size: int = CLOCK_HISTORY) -> None:
        self.now = 0.0
        self._walls: deque = deque(maxlen=size)      # (wall time when taken, simulated t)

    def update(self, t: float, wall: float) -> bool:
        """Take /clock t, come at wall; False (ignored) for a reordered, older message. A
        jump back of more than CLOCK_RESET_S is a reset, and followed."""
        if t >= self.now or t < self.now - CLOCK_RESET_S:
            self.now = t
            self._walls.append((wall, t))
            return True
        return False

    def at(self, wall: float) -> float:
        """The simulated time in force at wall: the newest /clock taken before it (the newest
        of all for wall <= 0, an instant not known)."""
        if wall > 0.0:
            for w, t in reversed(list(self._walls)):   # (a copy: the clock thread appends)
                if w <= wall:
                    return t
        return self.now


class SlotPacer:
    """The slots of a periodic loop on simulated time: each slot (period apart, phase from the
    first) is due once, at its time, even when /clock jumped over it, as long as it is at
    most catch_up slots behind; beyond that the loop skips to the present, keeping the phase.
    Counts the slots filled late (after /clock passed them) and the slots skipped."""

    def __init__(self, period: float, catch_up: int = SIM_CATCH_UP) -> None:
        self.period = period
        self.catch_up = catch_up
        self.due: float | None = None
        self.late = 0
        self.missed = 0

    def next_slot(self, now: float) -> float | None:
        """The slot to tick now that the simulated time is now, or None (none is due yet;
        also before any /clock, now <= 0). Call done() after ticking it."""
        now += SIM_TIME_EPS
        if now <= SIM_TIME_EPS:
            return None
        period = self.period
        if self.due is None or now < self.due - 2 * period:   # first slot, or time went back
            self.due = now - SIM_TIME_EPS
        if now < self.due:
            return None
        if now - self.due > self.catch_up * period:      # too far behind: skip, keep the phase
            skipped = int((now - self.due) // period)
            self.due += skipped * period
            self.missed += skipped
        if now - self.due >= period:
            self.late += 1                               # a slot filled after /clock passed it
        return self.due

    def done(self) -> None:
        self.due += self.period


def wait_while(cond: threading.Condition, waiting: Callable[[], bool], timeout: float,
               stop: threading.Event | None = None) -> bool:
    """Wait (wall clock, at most timeout) while waiting() holds; it is evaluated with cond
    held, and again whenever cond is notified (no polling: in the emulated vcan0 VM every
    wake-up is dear). Returns whether waiting() ended (False: timed out or stopped)."""
    deadline = time.monotonic() + timeout
    with cond:
        while waiting():
            if stop is not None and stop.is_set():
                return False
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            cond.wait(left)
    return True


class LockstepOwner:
    """The owner's side: after each /clock instant, wait until every peer that is around has
    answered it. A peer that does not answer within timeout_s is taken as gone (counted,
    said) until it shows again; peers of ``expect`` that have not shown themselves yet get no
    timeout, and the simulated time creeps (one instant per LOCKSTEP_CREEP_S) until they do.

    republish(t) publishes /clock t again (a subscriber may lose it); say(level, message)
    reports (the node logs it from its executor); stopped() ends a wait at shutdown."""

    def __init__(self, expect: Iterable[str], timeout_s: float, controller_period: float,
                 republish: Callable[[float], None], say: Callable[[str, str], None],
                 stopped: Callable[[], bool] = lambda: False) -> None:
        expect = list(expect)
        unknown = sorted(set(expect) - set(PEERS))
        if unknown:
            raise ValueError(f"lockstep_expect: unknown peers {unknown} (peers: "
                             f"{', '.join(PEERS)})")
        if not timeout_s > 0:
            raise ValueError(f"lockstep_timeout_s: must be > 0, got {timeout_s}")
        self.timeout_s = timeout_s
        self.controller_period = controller_period
        self._republish = republish
        self._say = say
        self._stopped = stopped
        self._sync = threading.Condition()
        self.frames = 0                        # the bridge's command frames taken (all time)
        self.controller_stamp = -math.inf      # s, stamp of the newest command
        self.peers = {p: False for p in PEERS}         # shown, not gone
        self.expected = set(expect)                    # not yet shown: no timeout for them
        self.waits = {p: 0 for p in PEERS}             # instants waited for
        self.timeouts = {p: 0 for p in PEERS}
        self.wait_s = 0.0                      # wall-clock s spent waiting, all peers
        self.answer_s = 0.0                    # running mean of a wait, wall-clock s
        self.clock_repeats = 0

    # -- the peers' answers (any thread) --------------------------------------------------------
    def frame_seen(self) -> None:
        """The bridge's command frame reached the owner."""
        with self._sync:
            self.frames += 1
            self._shown("can_bridge")

    def command_seen(self, stamp: float) -> None:
        """A controller command stamped stamp reached the owner."""
        with self._sync:
            self.controller_stamp = max(self.controller_stamp, stamp)
            self._shown("controller")

    def frames_now(self) -> int:
        """The frame count before an instant is published (the answer is a frame after it)."""
        with self._sync:
            return self.frames

    def _shown(self, peer: str) -> None:        # with _sync held
        if peer in self.expected:
            self.expected.discard(peer)
            self._say("info", f"lockstep: {peer} is up")
        self.peers[peer] = True
        self._sync.notify_all()

    # -- the wait after each instant (the model thread) -----------------------------------------
    def missing(self, t: float, frames_before: int, tolerance: float) -> list[str]:
        """The peers around that have not answered instant t yet (with _sync held). The
        controller's timer fires at multiples of its period: tolerance absorbs the float
        sums of the model time."""
        out = []
        if self.peers["can_bridge"] and self.frames <= frames_before:
            out.append("can_bridge")
        if (self.peers["controller"]
                and self.controller_stamp < t - self.controller_period + tolerance):
            out.append("controller")
        return out

    def await_answers(self, t: float, frames_before: int, tolerance: float) -> bool:
        """Wait until every peer around has answered /clock t; returns whether all did (False:
        one timed out, the time crept on for an expected peer, or stopped)."""
        start = time.monotonic()
        deadline = start + self.timeout_s
        interval = max(LOCKSTEP_REPEAT_S, 3.0 * self.answer_s)
        repeat_at = start + interval
        waited: set[str] = set()
        answered = False
        with self._sync:
            while not self._stopped():
                missing = self.missing(t, frames_before, tolerance)
                if not missing and not self.expected:
                    answered = True
                    break
                waited.update(missing)
                now = time.monotonic()
                if not missing and now - start >= LOCKSTEP_CREEP_S:
                    # a peer still starting: the next instant (its answer to this one may
                    # have been lost, or it needs the time to move: a timer's first period)
                    break
                left = deadline - now
                if not missing:
                    left = start + LOCKSTEP_CREEP_S - now
                elif left <= 0:
                    for peer in missing:
                        self.peers[peer] = False
                        self.timeouts[peer] += 1
                    self._say("warning",
                              f"lockstep: no answer from {', '.join(missing)} at t={t:.3f} s "
                              f"within {self.timeout_s:g} s; going on without until it "
                              f"shows again")
                    break
                self._sync.wait(max(min(left, repeat_at - time.monotonic()), 0.0005))
                if time.monotonic() >= repeat_at:
                    # a subscriber that lost the message (best effort: rclpy's own /clock
                    # subscription) gets it again
                    self._republish(t)
                    self.clock_repeats += 1
                    interval = min(2.0 * interval, LOCKSTEP_REPEAT_MAX_S)
                    repeat_at = time.monotonic() + interval
            for peer in waited:
                self.waits[peer] += 1
            took = time.monotonic() - start
            self.wait_s += took
            if answered:
                self.answer_s += 0.05 * (took - self.answer_s)
        return answered

    def report(self) -> dict:
        """The owner's figures for /diagnostics."""
        with self._sync:
            return dict(lockstep_expecting=",".join(sorted(self.expected)),
                        lockstep_wait_s=self.wait_s, lockstep_answer_s=self.answer_s,
                        clock_repeats=self.clock_repeats,
                        **{f"lockstep_{k}": v for k, v in self.peers.items()},
                        **{f"lockstep_waits_{k}": v for k, v in self.waits.items()},
                        **{f"lockstep_timeouts_{k}": v for k, v in self.timeouts.items()})


class ClockFollower:
    """A node's follower of /clock (use_sim_time): a helper node, spun by an executor in a
    thread of its own, takes every /clock into a ClockHistory and sets the node's own clock
    (for the stamps of /diagnostics and its timers), so neither waits for the node's executor.
    The node's own /clock subscription (rclpy's, of use_sim_time) is removed: a second one
    in the process cost the executor a callback per /clock for the same time. ``tick`` is set
    at every /clock."""

    def __init__(self, node, topic: str, qos, history: int = CLOCK_HISTORY) -> None:
        self.history = ClockHistory(history)
        self.tick = threading.Event()
        self._node = node
        self._helper = rclpy.create_node(f"{node.get_name()}_clock", context=node.context,
                                         use_global_arguments=False,    # not the node's remaps
                                         start_parameter_services=False, enable_rosout=False)
        self._helper.create_subscription(Clock, topic, self._on_clock, qos)
        for sub in list(node.subscriptions):
            if sub.topic_name == topic:
                node.destroy_subscription(sub)
        self._exec = SingleThreadedExecutor(context=node.context)
        self._exec.add_node(self._helper)
        threading.Thread(target=self._spin, name="clock", daemon=True).start()

    @property
    def now(self) -> float:
        return self.history.now

    def at(self, wall: float) -> float:
        return self.history.at(wall)

    def _spin(self) -> None:
        try:
            self._exec.spin()
        except Exception:          # shutting down
            pass

    def _on_clock(self, msg, info) -> None:
        t = time_from_msg(msg.clock)
        # the instant the owner published it (DDS's source timestamp, this host's wall clock),
        # not the instant this thread took it: the owner sends the frames measured at t after
        # publishing t, and a frame that reached the socket before this callback ran was
        # stamped with the previous step (every IMU sample 10 ms late, two at the same stamp)
        src = info.get("source_timestamp", 0) if isinstance(info, dict) else 0
        wall = src * 1e-9 if src and src > 0 else time.time()
        if self.history.update(t, wall):
            self._node.get_clock().set_ros_time_override(Time.from_msg(msg.clock))
        self.tick.set()

    def close(self) -> None:
        self._exec.shutdown(timeout_sec=1.0)
        self._helper.destroy_node()
