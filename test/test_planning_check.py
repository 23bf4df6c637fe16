"""The independent checker (opm_control.planning.check) against profiles whose kinematics
are known in closed form: if it mis-measures, every other planner test is worthless."""
import numpy as np
import pytest

from opm_control.opm import OPM
from opm_control.planning import check

OPM_T = OPM(1.0, -1.0, 2.0, 0.5, 0.5)


def _constant_accel(a=0.8, v0=2.0, length=100.0, ds=1.0):
    s = np.arange(0.0, length + ds / 2, ds)
    v = np.sqrt(v0 ** 2 + 2 * a * s)
    t = (v - v0) / a
    return s, v, t


def test_constant_acceleration_is_measured_exactly():
    s, v, t = _constant_accel()
    m = check.measure(s, s, np.zeros_like(s), v, t)
    assert np.allclose(m["a_x"], 0.8, atol=1e-9)
    assert np.allclose(m["a_x_s"], 0.8, atol=1e-9)
    assert np.allclose(m["j_x"], 0.0, atol=1e-6)
    assert np.allclose(m["curvature"], 0.0)
    assert m["t_consistency"] < 1e-9


def test_constant_jerk_is_measured():
    # a(t) = j t from rest: v = j t^2/2, s = j t^3/6, sampled every 0.5 m from s = 1 m
    j = 0.4
    s = np.arange(1.0, 60.0, 0.5)
    t = np.cbrt(6 * s / j)
    v = 0.5 * j * t ** 2
    m = check.measure(s, s, np.zeros_like(s), v, t)
    assert np.allclose(m["a_x"][1:-1], j * t[1:-1], rtol=1e-3)
    assert np.allclose(m["j_x"][2:-2], j, rtol=1e-2)


def test_circle_curvature_sign_and_value():
    R = 25.0
    th = np.linspace(0, 1.5, 60)
    x, y = R * np.sin(th), R * (1 - np.cos(th))       # turning left
    k = check.menger_curvature(x, y)
    assert np.allclose(k, 1 / R, rtol=1e-9)
    assert np.allclose(check.menger_curvature(x, -y), -1 / R, rtol=1e-9)  # right
    closed = check.menger_curvature(R * np.cos(th * 4), R * np.sin(th * 4))
    assert np.allclose(closed[1:-1], 1 / R, rtol=1e-9)


def test_lateral_acceleration_and_jerk_on_a_circle():
    R, v0, a = 20.0, 3.0, 0.5
    s = np.arange(0.0, 40.0, 0.5)
    v = np.sqrt(v0 ** 2 + 2 * a * s)
    t = (v - v0) / a
    x, y = R * np.sin(s / R), R * (1 - np.cos(s / R))
    m = check.measure(s, x, y, v, t)
    assert np.allclose(m["a_y"], v ** 2 / R, rtol=1e-3)
    # d(v^2/R)/dt = 2 v a / R
    assert np.allclose(m["j_y"][1:-1], 2 * v[1:-1] * a / R, rtol=1e-3)


def test_violations_report_excess_in_percent():
    s, v, t = _constant_accel(a=1.05)            # 5 % over a_x_max = 1.0
    res = check.check_profile(s, s, np.zeros_like(s), v, t, OPM_T, v_limit=100.0)
    assert res["a_x_max"] == pytest.approx(5.0, abs=0.01)
    assert res["a_x_min"] < 0 and res["a_y_max"] < 0
    res = check.check_profile(s, s, np.zeros_like(s), v, t, OPM_T, v_limit=v.max() / 1.02)
    assert res["speed"] == pytest.approx(2.0, abs=0.01)


def test_start_jerk_catches_an_acceleration_step():
    s, v, t = _constant_accel(a=0.8)
    m = check.measure(s, s, np.zeros_like(s), v, t, a0=0.0)   # claims a0 = 0, moves at 0.8
    res = check.violations({**m, "v": v}, OPM_T)
    assert m["j_x_start"] > 0.5 and res["j_x_max"] > 0
    m_ok = check.measure(s, s, np.zeros_like(s), v, t, a0=0.8)
    assert abs(m_ok["j_x_start"]) < 1e-6


def test_mask_leaves_out_samples():
    s, v, t = _constant_accel(a=0.8)
    v = v.copy()
    v[:10] *= 1.5                                 # garbage at the start only
    mask = s >= 20
    a = check.check_profile(s, s, 0 * s, v, t, OPM_T, v_limit=100.0)
    b = check.check_profile(s, s, 0 * s, v, t, OPM_T, v_limit=100.0, mask=mask)
    assert a["a_x_max"] > 10 and b["a_x_max"] < 0
