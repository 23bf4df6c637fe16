"""The closed loop's judgement of a drive (opm_control/tools/closed_loop.py _metrics), on a
synthetic recording: a straight 100 m drive that accelerates, cruises and brakes inside the
OPM, sampled at 10 Hz. Checked: compliance, lateral error and travel time come out as built,
a lost acceleration message is left out and counted (not judged a violation), and a real
excursion is found where it is."""
import math
import threading
from types import SimpleNamespace

import numpy as np
import pytest

from opm_control.opm import preset
from opm_control.tools.closed_loop import SAMPLE_HZ, _metrics

OPM = preset("cautious")
DT = 1.0 / SAMPLE_HZ
T_PLAN = 1.0          # s: the plan's stamp; the car departs just after it


def _ramp(t, t0, rate=0.4, top=0.6):
    return np.clip((t - t0) * rate, 0.0, top)


def _drive():
    """Samples (t, x, v, a, index of rest) of a jerk-limited drive (|j_x| 0.4, |a_x| 0.6):
    up to 4.8 m/s, cruise, brake to rest at 29.5 s; stamps from T_PLAN."""
    t = np.round(np.arange(0.0, 40.0, DT), 6)
    a = (_ramp(t, 0.0) - _ramp(t, 8.0)) - (_ramp(t, 20.0) - _ramp(t, 28.0))
    v = np.concatenate([[0.0], np.cumsum(0.5 * (a[1:] + a[:-1]) * DT)])
    stop = int(np.argmax(t >= 29.5))
    a[stop:], v[stop:] = 0.0, 0.0
    v = np.maximum(v, 0.0)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * DT)])
    return t + T_PLAN, x, v, a, stop


def _recorder(t, x, v, a, lateral_m, lose=()):
    rec = SimpleNamespace(lock=threading.Lock(), truth=[], accel={}, jerk={}, est_accel=[],
                          est_jerk=[])
    j = np.concatenate([[0.0], np.diff(a) / DT])
    for i, (ti, xi, vi, ai) in enumerate(zip(t, x, v, a)):
        ns = int(round(ti * 1e9))
        rec.truth.append((ns, xi, lateral_m, 0.0, vi, 0.0, 0.0))
        if i not in lose:
            rec.accel[ns] = (ai, 0.0)
            rec.jerk[ns] = (j[i], 0.0)
        rec.est_accel.append((ti, ai, 0.0))
        rec.est_jerk.append((ti, j[i], 0.0))
    return rec


def _plan(x_end: float, t_end: float) -> dict:
    n = 200
    xs = np.linspace(0.0, x_end, n)
    return {"x": xs, "y": np.zeros(n), "yaw": np.zeros(n), "v": np.full(n, 1.0),
            "a_x": np.zeros(n), "a_y": np.zeros(n), "yaw_rate": np.zeros(n),
            "t": np.linspace(0.0, t_end, n)}


def _departure() -> int:
    """The first sample the judge counts as moving (closed_loop DEPART_SPEED)."""
    from opm_control.tools.closed_loop import DEPART_SPEED
    return int(np.argmax(_drive()[2] > DEPART_SPEED))


def _judge(lateral_m=0.01, lose=(), spike_at=None):
    t, x, v, a, stop = _drive()
    if spike_at is not None:
        a = a.copy()
        a[spike_at] = OPM.a_x_max + 0.5          # one sample far outside the box
    rec = _recorder(t, x, v, a, lateral_m, lose)
    cols = _plan(float(x[stop]), float(t[stop] - t[0]))
    return _metrics(rec, OPM, cols, T_PLAN), t, stop


def test_a_clean_drive_is_inside_everywhere():
    m, t, stop = _judge()
    assert m["departed"] and m["reached_end"]
    assert m["accel_compliance_pct"] == 100.0 and m["jerk_compliance_pct"] == 100.0
    assert m["samples_missing_accel"] == 0 and m["samples_missing_jerk"] == 0
    assert m["lateral_error_max_m"] == pytest.approx(0.01, abs=1e-6)
    assert m["lateral_error_rms_m"] == pytest.approx(0.01, abs=1e-6)
    assert m["travel_time_s"] == pytest.approx(t[stop] - t[_departure()], abs=2 * DT)


def test_a_lost_acceleration_message_is_left_out_and_counted():
    m, _, _ = _judge(lose={50, 51, 120})
    assert m["accel_compliance_pct"] == 100.0 and m["jerk_compliance_pct"] == 100.0
    assert m["samples_missing_accel"] == 3
    assert m["samples_missing_jerk"] == 5           # the intervals that end at 50, 51, 52, 120, 121
    assert m["accel_violations"] == [] and m["jerk_violations"] == []


def test_a_real_excursion_is_found_where_it_is():
    m, t, _ = _judge(spike_at=100)
    assert m["accel_compliance_pct"] < 100.0
    assert [v["t_s"] for v in m["accel_violations"]] == [round(t[100] - t[_departure()], 2)]
    assert m["jerk_compliance_pct"] < 100.0          # into and out of the spike
    assert not math.isnan(m["accel_violations"][0]["a_x"])
