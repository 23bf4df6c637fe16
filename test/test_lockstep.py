"""ros/lockstep.py on its own: the follower's clock history and slot pacing, the owner's wait
for its peers (threads, no ROS graph). The nodes that use them are tested as processes in
test_can_nodes.py (the start-up orders, the simulated clock) and every simulated-time drive."""
from __future__ import annotations

import threading
import time

import pytest

from opm_control.ros.lockstep import (LOCKSTEP_CREEP_S, ClockHistory, LockstepOwner,
                                      SlotPacer, wait_while)

PERIOD = 0.01


# -- ClockHistory ---------------------------------------------------------------------------------
def test_history_follows_forward_ignores_reordering_and_follows_a_reset():
    h = ClockHistory()
    assert h.update(1.00, wall=100.0) and h.now == 1.00
    assert h.update(1.01, wall=100.1) and h.now == 1.01
    assert not h.update(1.005, wall=100.2) and h.now == 1.01     # a late, older message
    assert h.update(1.01, wall=100.3)                            # the same instant again
    assert h.update(0.0, wall=100.4) and h.now == 0.0            # a reset (> 1 s back)


def test_history_gives_the_time_in_force_when_a_frame_came():
    h = ClockHistory(size=4)
    for k in range(6):
        h.update(0.01 * k, wall=10.0 + k)
    assert h.at(12.5) == pytest.approx(0.02)       # the /clock taken before the frame
    assert h.at(15.0) == pytest.approx(0.05)
    assert h.at(0.0) == pytest.approx(0.05)        # no kernel stamp: the newest
    # older than what is remembered: the newest (not a time from before the history)
    assert h.at(10.5) == pytest.approx(0.05)


# -- SlotPacer ------------------------------------------------------------------------------------
def _ticks(pacer: SlotPacer, now: float) -> list[float]:
    out = []
    while (due := pacer.next_slot(now)) is not None:
        out.append(round(due, 6))
        pacer.done()
    return out


def test_every_slot_is_ticked_once_even_when_clock_jumps_over_it():
    p = SlotPacer(PERIOD, catch_up=5)
    assert p.next_slot(0.0) is None                # no /clock yet
    assert _ticks(p, 1.0) == [1.0]
    assert _ticks(p, 1.005) == []                  # not due yet
    assert _ticks(p, 1.01) == [1.01]
    # /clock jumped 3 slots: each is ticked at its own time, the two passed ones late
    assert _ticks(p, 1.04) == [1.02, 1.03, 1.04]
    assert p.late == 2 and p.missed == 0


def test_far_behind_skips_to_the_present_keeping_the_phase():
    p = SlotPacer(PERIOD, catch_up=5)
    _ticks(p, 1.0)
    got = _ticks(p, 1.2)                           # 20 slots on: beyond catch_up
    assert got[-1] == pytest.approx(1.2) and len(got) <= 6
    assert p.missed >= 14
    assert all(abs(round((t - 1.0) / PERIOD) * PERIOD - (t - 1.0)) < 1e-9 for t in got)


def test_time_going_back_restarts_the_slots():
    p = SlotPacer(PERIOD)
    _ticks(p, 5.0)
    assert _ticks(p, 0.5) == [0.5]                 # a new run of the simulation


# -- wait_while -----------------------------------------------------------------------------------
def test_wait_while_wakes_on_notify_not_on_the_timeout():
    cond = threading.Condition()
    box = {"ready": False}

    def later():
        time.sleep(0.05)
        with cond:
            box["ready"] = True
            cond.notify_all()
    threading.Thread(target=later).start()
    t0 = time.monotonic()
    assert wait_while(cond, lambda: not box["ready"], timeout=5.0)
    assert time.monotonic() - t0 < 2.0


def test_wait_while_times_out_and_stops():
    cond = threading.Condition()
    t0 = time.monotonic()
    assert not wait_while(cond, lambda: True, timeout=0.05)
    assert 0.04 <= time.monotonic() - t0 < 1.0
    stop = threading.Event()
    stop.set()
    assert not wait_while(cond, lambda: True, timeout=5.0, stop=stop)


# -- LockstepOwner --------------------------------------------------------------------------------
class Owner:
    """A LockstepOwner with its republished instants and its reports recorded."""

    def __init__(self, expect=(), timeout_s=0.3):
        self.repeats: list[float] = []
        self.said: list[tuple[str, str]] = []
        self.stop = threading.Event()
        self.o = LockstepOwner(expect, timeout_s, controller_period=0.02,
                               republish=self.repeats.append,
                               say=lambda lv, m: self.said.append((lv, m)),
                               stopped=self.stop.is_set)


def _answer_later(delay: float, fn, *args) -> None:
    def run():
        time.sleep(delay)
        fn(*args)
    threading.Thread(target=run, daemon=True).start()


def test_owner_waits_for_both_peers_of_the_instant():
    w = Owner()
    w.o.frame_seen()
    w.o.command_seen(0.98)
    before = w.o.frames_now()
    _answer_later(0.05, w.o.frame_seen)
    _answer_later(0.10, w.o.command_seen, 1.0)
    t0 = time.monotonic()
    assert w.o.await_answers(1.0, before, tolerance=0.0025)
    took = time.monotonic() - t0
    assert 0.08 <= took < 0.3, took                # until the later of the two answers
    assert w.o.waits == {"can_bridge": 1, "controller": 1}
    assert w.o.timeouts == {"can_bridge": 0, "controller": 0}


def test_a_command_within_the_controllers_period_answers_the_instant():
    w = Owner()
    w.o.command_seen(0.98)     # its step at 0.98 answers the instants before its next step
    assert w.o.missing(0.99, 0, tolerance=0.0025) == []
    assert w.o.missing(1.0, 0, tolerance=0.0025) == ["controller"]    # the step at 1.0 is due
    w.o.command_seen(1.0)
    assert w.o.missing(1.0, 0, tolerance=0.0025) == []


def test_a_silent_peer_is_taken_as_gone_until_it_shows_again():
    w = Owner(timeout_s=0.2)
    w.o.frame_seen()
    t0 = time.monotonic()
    assert not w.o.await_answers(1.0, w.o.frames_now(), tolerance=0.0025)
    assert 0.18 <= time.monotonic() - t0 < 1.0
    assert w.o.timeouts["can_bridge"] == 1 and not w.o.peers["can_bridge"]
    assert w.said and w.said[-1][0] == "warning" and "can_bridge" in w.said[-1][1]
    assert w.repeats and all(t == 1.0 for t in w.repeats)   # /clock sent again meanwhile
    # gone: the next instant does not wait for it
    t0 = time.monotonic()
    assert w.o.await_answers(1.01, w.o.frames_now(), tolerance=0.0025)
    assert time.monotonic() - t0 < 0.05
    w.o.frame_seen()                                          # it shows again
    assert w.o.peers["can_bridge"]


def test_the_time_creeps_while_an_expected_peer_has_not_shown_itself():
    w = Owner(expect=["controller"], timeout_s=0.05)
    w.o.frame_seen()
    t0 = time.monotonic()
    # the bridge answers at once; the controller never came: no timeout for it, one creep
    _answer_later(0.01, w.o.frame_seen)
    assert not w.o.await_answers(1.0, w.o.frames_now(), tolerance=0.0025)
    took = time.monotonic() - t0
    assert LOCKSTEP_CREEP_S * 0.9 <= took < LOCKSTEP_CREEP_S + 0.5, took
    assert w.o.timeouts["controller"] == 0 and w.o.report()["lockstep_expecting"] == "controller"
    w.o.command_seen(1.0)
    assert w.o.report()["lockstep_expecting"] == ""
    assert ("info", "lockstep: controller is up") in w.said


def test_a_stopped_owner_does_not_wait():
    w = Owner(timeout_s=5.0)
    w.o.frame_seen()
    w.stop.set()
    t0 = time.monotonic()
    assert not w.o.await_answers(1.0, w.o.frames_now(), tolerance=0.0025)
    assert time.monotonic() - t0 < 0.5


def test_unknown_peers_and_a_bad_timeout_are_refused():
    with pytest.raises(ValueError, match="unknown peers"):
        LockstepOwner(["planner"], 1.0, 0.02, republish=print, say=print)
    with pytest.raises(ValueError, match="lockstep_timeout_s"):
        LockstepOwner([], 0.0, 0.02, republish=print, say=print)
