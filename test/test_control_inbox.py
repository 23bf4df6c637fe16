"""The controller node's reorder buffer (opm_control/control/inbox.py)."""
import pytest

from opm_control.control.inbox import ReorderBuffer


def test_releases_in_stamp_order_after_the_window():
    buf, got = ReorderBuffer(0.02), []
    for t, what in [(0.05, "pose"), (0.04, "imu"), (0.06, "imu"), (0.05, "speed")]:
        buf.push(t, lambda t, w: got.append((t, w)), what)
    assert buf.release(0.035) == 0                   # nothing before 0.015
    assert buf.release(0.075) == 3                   # up to 0.055
    assert got == [(0.04, "imu"), (0.05, "pose"), (0.05, "speed")]
    buf.release(0.10)
    assert got == [(0.04, "imu"), (0.05, "pose"), (0.05, "speed"), (0.06, "imu")]
    assert buf.late == 0 and len(buf) == 0 and buf.released == 4


def test_equal_stamps_keep_their_arrival_order_and_late_readings_are_dropped():
    buf, got = ReorderBuffer(0.0), []
    buf.push(1.0, lambda t: got.append("a"))
    buf.push(1.0, lambda t: got.append("b"))
    assert buf.release(1.0) == 2
    buf.push(0.9, lambda t: got.append("late"))
    buf.push(1.1, lambda t: got.append("c"))
    assert buf.release(1.2) == 1
    assert got == ["a", "b", "c"] and buf.late == 1 and len(buf) == 0


def test_window_must_not_be_negative():
    with pytest.raises(ValueError, match="window_s"):
        ReorderBuffer(-0.1)
