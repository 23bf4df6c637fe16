"""Receive checks: counters, checksums, timing, bad-frame runs."""
from __future__ import annotations

from pathlib import Path

import pytest

from opm_control.can import (Codec, DecodeError, DecodeErrorReason, Kind, RxChecker, RxEvent,
                             RxMonitor, counter_step, next_counter)
from opm_control.can.checksum import CounterGen
from opm_control.can.records import SteeringAngle, WheelSpeeds

PERIOD = 0.01
CAN_YAML = Path(__file__).resolve().parents[1] / "config" / "can.yaml"


@pytest.fixture(scope="module")
def codec():
    return Codec.from_config(CAN_YAML)


@pytest.fixture
def checker(codec):
    return RxChecker(Kind.STEERING_ANGLE, codec.timeout_s(Kind.STEERING_ANGLE))


def _frame(codec, counter):
    return codec.decode_frame(codec.encode(SteeringAngle(0.01), counter))


def test_counter_helpers():
    assert next_counter(15) == 0 and next_counter(3) == 4
    assert counter_step(15, 0) == 1 and counter_step(4, 4) == 0 and counter_step(14, 1) == 3
    gen = CounterGen()
    assert [gen() for _ in range(18)] == list(range(16)) + [0, 1]


def test_clean_sequence_with_wraparound(codec, checker):
    for i in range(40):
        v = checker.check(_frame(codec, i % 16), now=i * PERIOD)
        assert v.ok and v.accepted, (i, v)
    assert checker.counts[RxEvent.OK] == 40 and checker.bad_run == 0
    assert not checker.timed_out(39 * PERIOD)


def test_skipped_counter_is_flagged_and_counted(codec, checker):
    checker.check(_frame(codec, 3), now=0.0)
    v = checker.check(_frame(codec, 6), now=PERIOD)
    assert RxEvent.COUNTER_SKIP in v.events and v.missed == 2 and v.accepted
    assert checker.missed == 2 and checker.bad_run == 1
    assert checker.check(_frame(codec, 7), now=2 * PERIOD).ok
    assert checker.bad_run == 0


def test_repeated_counter_is_rejected(codec, checker):
    checker.check(_frame(codec, 3), now=0.0)
    v = checker.check(_frame(codec, 3), now=PERIOD)
    assert v.events == {RxEvent.COUNTER_REPEAT} and not v.accepted
    assert checker.counts[RxEvent.COUNTER_REPEAT] == 1


def test_bad_checksum_is_rejected_and_does_not_move_the_counter(codec, checker):
    checker.check(_frame(codec, 3), now=0.0)
    frame = codec.encode(SteeringAngle(0.01), 4)
    data = bytearray(frame.data)
    data[0] ^= 0x01
    bad = codec.decode(frame.arbitration_id, bytes(data))
    assert bad.reason is DecodeErrorReason.BAD_CHECKSUM
    v = checker.check(bad, now=PERIOD)
    assert v.events == {RxEvent.BAD_CHECKSUM} and not v.accepted
    # the next good frame (counter 4, re-sent) is in sequence with the last good one (3)
    assert checker.check(_frame(codec, 4), now=2 * PERIOD).ok


def test_wrong_length_is_a_bad_frame(codec, checker):
    err = codec.decode(codec.frame_id(Kind.STEERING_ANGLE), b"\x00\x01")
    v = checker.check(err, now=0.0)
    assert v.events == {RxEvent.BAD_FRAME} and not v.accepted


def test_late_arrival_and_timeout(codec, checker):
    timeout = checker.timeout_s
    assert checker.timed_out(0.0)                      # nothing received yet
    checker.check(_frame(codec, 0), now=0.0)
    assert not checker.timed_out(timeout)              # exactly at the timeout: still fresh
    assert checker.timed_out(timeout + 1e-3)
    v = checker.check(_frame(codec, 1), now=timeout + 1e-3)
    assert RxEvent.LATE in v.events and v.accepted
    assert checker.counts[RxEvent.LATE] == 1
    v = checker.check(_frame(codec, 2), now=timeout + 1e-3 + PERIOD)
    assert v.ok


def test_bad_run_counts_consecutive_bad_frames(codec, checker):
    checker.check(_frame(codec, 0), now=0.0)
    for i in range(1, 6):
        checker.check(_frame(codec, 0), now=i * PERIOD)       # repeats
        assert checker.bad_run == i
    checker.check(_frame(codec, 1), now=6 * PERIOD)
    assert checker.bad_run == 0


def test_monitor_tracks_each_message(codec):
    mon = RxMonitor.for_codec(codec, (Kind.STEERING_ANGLE, Kind.WHEEL_SPEEDS))
    mon.feed(_frame(codec, 0), 0.0)
    mon.feed(codec.decode_frame(codec.encode(WheelSpeeds(1, 1, 1, 1), 0)), 0.0)
    mon.feed(_frame(codec, 0), PERIOD)                         # repeat on SAS only
    mon.feed(codec.decode(0x123, b""), PERIOD)                 # unknown id
    assert mon.bad_run == 1 and mon.unknown == 1
    assert mon.timed_out(0.2) == (Kind.STEERING_ANGLE, Kind.WHEEL_SPEEDS)
    assert mon.timed_out(0.04) == ()
    assert mon.stats()["steering_angle"]["counter_repeat"] == 1


def _corrupt(codec, counter):
    frame = codec.encode(SteeringAngle(0.01), counter)
    data = bytearray(frame.data)
    data[0] ^= 0x01
    return codec.decode(frame.arbitration_id, bytes(data))


def test_gap_left_by_rejected_frames_is_not_a_second_fault(codec, checker):
    """Bad-checksum frames consume counters; the good frame after them is in sequence."""
    checker.check(_frame(codec, 0), now=0.0)
    for c in (1, 2, 3):
        checker.check(_corrupt(codec, c), now=c * PERIOD)
    assert checker.bad_run == 3
    v = checker.check(_frame(codec, 4), now=4 * PERIOD)
    assert v.ok and checker.bad_run == 0 and v.missed == 3
    assert checker.counts[RxEvent.COUNTER_SKIP] == 0


def test_loss_beyond_the_rejected_frames_is_a_skip(codec, checker):
    checker.check(_frame(codec, 0), now=0.0)
    checker.check(_corrupt(codec, 1), now=PERIOD)
    v = checker.check(_frame(codec, 4), now=2 * PERIOD)       # 2 and 3 never arrived
    assert RxEvent.COUNTER_SKIP in v.events and checker.bad_run == 2
