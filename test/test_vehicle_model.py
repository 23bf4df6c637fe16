"""Vehicle model: Table 1 parameters, steady cornering vs the understeer gradient, actuator
lags, standstill, no reversing, the longitudinal map and its inverse, determinism."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from opm_control.vehicle import ActuatorCommand, LongitudinalMap, VehicleModel, VehicleParams
from opm_control.vehicle.model import VehicleState

VEHICLE_YAML = Path(__file__).resolve().parents[1] / "config" / "vehicle.yaml"
P = VehicleParams.load(VEHICLE_YAML)


def model(**reset) -> VehicleModel:
    m = VehicleModel(P)
    if reset:
        m.reset(**reset)
    return m


def crossing_time(t, y, level):
    """First time y crosses level (linear interpolation)."""
    t, y = np.asarray(t), np.asarray(y)
    i = int(np.argmax(y >= level))
    assert y[i] >= level, "never crossed"
    return t[i - 1] + (level - y[i - 1]) * (t[i] - t[i - 1]) / (y[i] - y[i - 1])


def test_table1_parameters():
    c = P.chassis
    assert (c.mass, c.yaw_inertia, c.lf, c.lr) == (1740.0, 3000.0, 1.4, 1.65)
    assert c.cornering_stiffness_front == c.cornering_stiffness_rear == 81000.0
    assert c.wheelbase == pytest.approx(3.05)
    assert c.understeer_gradient == pytest.approx(1740.0 / 3.05 * (1.65 - 1.4) / 81000.0)
    assert P.integration.dt == pytest.approx(0.005)


# -- steady-state cornering ------------------------------------------------------------------------
def _steady_corner(v_ref, delta, seconds=12.0):
    m = model(vx=v_ref, steering_angle=delta)
    for _ in range(int(seconds / m.dt)):
        s = m.state
        ff = m.map.pedals_for_accel(0.0, s.vx)[0]
        thr = min(max(ff + 0.5 * (v_ref - s.vx), 0.0), 1.0)
        m.step(ActuatorCommand(delta, thr, 0.0))
    return m.state


@pytest.mark.parametrize("v_ref, delta", [(10.0, 0.04), (15.0, 0.03), (20.0, 0.02),
                                          (20.0, -0.02)])
def test_steady_cornering_matches_the_understeer_gradient(v_ref, delta):
    s = _steady_corner(v_ref, delta)
    L, K = P.chassis.wheelbase, P.chassis.understeer_gradient
    assert s.vx == pytest.approx(v_ref, rel=0.01)
    assert abs(s.j_y) < 0.05 and abs(s.a_x) < 0.05            # settled
    R = s.speed / s.yaw_rate                                    # signed radius
    a_y = s.a_y
    assert a_y == pytest.approx(s.vx * s.yaw_rate, rel=0.01)   # IMU a_y is centripetal here
    assert a_y == pytest.approx(s.speed ** 2 / R, rel=0.01)
    predicted = L / R + K * a_y
    assert delta == pytest.approx(predicted, rel=0.01)
    # and the understeer term is really there (a kinematic model would give K = 0)
    assert (delta - L / R) / a_y == pytest.approx(K, rel=0.02)


# -- actuator step responses -----------------------------------------------------------------------
def test_steering_lag_time_constant():
    m = model(vx=10.0)
    step = math.radians(1.0)                   # small: the rate limit is not reached
    ts, ys = [0.0], [0.0]
    for _ in range(int(1.0 / m.dt)):
        s = m.step(ActuatorCommand(step, *m.map.pedals_for_accel(0.0, m.state.vx)))
        ts.append(s.t)
        ys.append(s.steering_angle)
    assert max(abs(np.diff(ys))) / m.dt < P.steering.max_rate
    tau = crossing_time(ts, ys, step * (1.0 - math.exp(-1.0)))
    assert tau == pytest.approx(P.steering.time_constant, rel=0.02)
    assert ys[-1] == pytest.approx(step, rel=1e-3)


def test_steering_rate_limit_and_mechanical_stop():
    m = model()
    ys = [m.state.steering_angle]
    for _ in range(int(2.0 / m.dt)):
        ys.append(m.step(ActuatorCommand(math.radians(90.0))).steering_angle)
    rates = np.diff(ys) / m.dt
    assert rates.max() == pytest.approx(P.steering.max_rate, rel=1e-6)
    assert ys[-1] == pytest.approx(P.steering.max_angle, rel=1e-3)


def test_released_mdps_holds_the_angle():
    m = model(vx=5.0, steering_angle=0.1)
    s = m.run(ActuatorCommand(-0.3, *m.map.pedals_for_accel(0.0, 5.0), steer_enable=False), 1.0)
    assert s.steering_angle == pytest.approx(0.1)


def test_throttle_lag_time_constant_in_acceleration():
    v0 = 8.0
    m = model(vx=v0)
    thr0 = m.state.throttle
    a0 = m.state.a_x
    thr1 = thr0 + 0.3
    ts, ys, js = [0.0], [0.0], []
    for _ in range(int(3.0 / m.dt)):
        s = m.step(ActuatorCommand(0.0, thr1, 0.0))
        ts.append(s.t)
        ys.append(s.a_x - a0)
        js.append(s.j_x)
    final = 0.3 * P.powertrain.max_drive_force / P.chassis.mass
    tau = crossing_time(ts, ys, final * (1.0 - math.exp(-1.0)))
    assert tau == pytest.approx(P.powertrain.time_constant, rel=0.03)
    # the lag gives a finite jerk, largest at the start of the step: dF / (m tau)
    assert max(js) == pytest.approx(final / P.powertrain.time_constant, rel=0.02)
    assert js[0] == max(js)


def test_drive_force_lag_from_standstill():
    m = model()
    ts, ys = [0.0], [0.0]
    for _ in range(int(2.0 / m.dt)):
        s = m.step(ActuatorCommand(0.0, 0.5, 0.0))
        ts.append(s.t)
        ys.append(s.drive_force)
    final = 0.5 * P.powertrain.max_drive_force
    tau = crossing_time(ts, ys, final * (1.0 - math.exp(-1.0)))
    assert tau == pytest.approx(P.powertrain.time_constant, rel=0.02)
    assert m.state.vx > 0.0 and not m.state.standstill


def test_brake_lag_time_constant_in_deceleration():
    m = model(vx=15.0)
    a0 = m.state.a_x
    ts, ys = [0.0], [0.0]
    for _ in range(int(1.5 / m.dt)):
        s = m.step(ActuatorCommand(0.0, 0.0, 0.3))
        ts.append(s.t)
        ys.append(a0 - s.a_x)                     # deceleration gained
    final_force = 0.3 * P.brake.max_brake_force
    # the throttle (holding 15 m/s) releases with its own lag at the same time; take it out
    thr0 = m.map.pedals_for_accel(0.0, 15.0)[0]
    ts_a = np.asarray(ts)
    drive = thr0 * np.exp(-ts_a / P.powertrain.time_constant) * m.map.max_drive_force(15.0)
    brake_part = np.asarray(ys) - (thr0 * m.map.max_drive_force(15.0) - drive) / P.chassis.mass
    tau = crossing_time(ts, brake_part, final_force / P.chassis.mass * (1.0 - math.exp(-1.0)))
    assert tau == pytest.approx(P.brake.time_constant, rel=0.03)


def test_power_limit_at_speed():
    lm = LongitudinalMap(P)
    v = 25.0
    assert lm.max_drive_force(v) == pytest.approx(P.powertrain.max_power / v)
    assert lm.max_drive_force(1.0) == pytest.approx(P.powertrain.max_drive_force)


# -- standstill and no reversing -------------------------------------------------------------------
@pytest.mark.parametrize("cmd", [
    ActuatorCommand(),
    ActuatorCommand(brake=1.0),
    ActuatorCommand(steering_angle=0.5),                   # steering at standstill
    ActuatorCommand(throttle=0.02),                        # less than rolling resistance
    ActuatorCommand(throttle=0.8, brake=0.5),              # brake holds against the engine
])
def test_a_stopped_car_stays_stopped(cmd):
    m = model()
    for _ in range(int(10.0 / m.dt)):
        s = m.step(cmd)
        assert s.standstill
        assert (s.x, s.y, s.yaw, s.vx, s.vy, s.yaw_rate, s.a_x, s.a_y) == (0.0,) * 8
    assert all(math.isfinite(v) for v in (s.j_x, s.j_y, s.steering_angle))


def test_braking_to_a_stop_never_reverses():
    m = model(vx=5.0)
    xs = [m.state.x]
    for _ in range(int(5.0 / m.dt)):
        s = m.step(ActuatorCommand(0.05, 0.0, 1.0))
        assert s.vx >= 0.0
        xs.append(s.x)
    assert s.standstill and s.vx == 0.0
    assert all(b >= a for a, b in zip(xs, xs[1:]))
    stop_x = s.x
    s = m.run(ActuatorCommand(0.05, 0.0, 1.0), 3.0)
    assert s.x == stop_x


def test_coasting_car_comes_to_rest():
    m = model(vx=2.0)
    s = m.run(ActuatorCommand(), 30.0)
    assert s.standstill and s.vx == 0.0


def test_pulling_away_from_standstill_with_steering_is_finite_and_smooth():
    m = model()
    prev = m.state
    for _ in range(int(8.0 / m.dt)):
        s = m.step(ActuatorCommand(0.3, 0.4, 0.0))
        vals = (s.x, s.y, s.yaw, s.vx, s.vy, s.yaw_rate, s.a_x, s.a_y)
        assert all(math.isfinite(v) for v in vals)
        if not prev.standstill:
            assert abs(s.yaw_rate - prev.yaw_rate) < 0.01    # no kick through the blend band
        prev = s
    assert s.vx > P.integration.blend_speed_high


def test_low_speed_is_kinematic():
    delta = 0.3
    m = model(vx=0.5, steering_angle=delta)
    s = m.run(ActuatorCommand(delta, m.map.pedals_for_accel(0.0, 0.5)[0], 0.0), 2.0)
    L, lr = P.chassis.wheelbase, P.chassis.lr
    assert s.yaw_rate == pytest.approx(s.vx * math.tan(delta) / L, rel=0.01)
    assert s.vy == pytest.approx(lr * s.yaw_rate, rel=0.01)


# -- longitudinal map ------------------------------------------------------------------------------
LMAP = LongitudinalMap(P)


@settings(max_examples=200, deadline=None)
@given(v=st.floats(0.1, 45.0), frac=st.floats(0.0, 1.0))
def test_inverse_map_round_trips(v, frac):
    lo, hi = LMAP.accel_range(v)
    a = lo + frac * (hi - lo)
    thr, brk = LMAP.pedals_for_accel(a, v)
    assert 0.0 <= thr <= 1.0 and 0.0 <= brk <= 1.0 and thr * brk == 0.0
    assert LMAP.accel_for_pedals(thr, brk, v) == pytest.approx(a, abs=1e-9)


@settings(max_examples=100, deadline=None)
@given(v=st.floats(0.1, 45.0), thr=st.floats(0.0, 1.0), brk=st.floats(0.0, 1.0))
def test_forward_then_inverse_recovers_single_pedal(v, thr, brk):
    for pedals in ((thr, 0.0), (0.0, brk)):
        a = LMAP.accel_for_pedals(*pedals, v)
        back = LMAP.pedals_for_accel(a, v)
        assert LMAP.accel_for_pedals(*back, v) == pytest.approx(a, abs=1e-9)


def test_inverse_map_clips_outside_the_range():
    lo, hi = LMAP.accel_range(10.0)
    assert LMAP.pedals_for_accel(hi + 5.0, 10.0) == (1.0, 0.0)
    assert LMAP.pedals_for_accel(lo - 5.0, 10.0) == (0.0, 1.0)
    assert LMAP.pedals_for_accel(LMAP.coast_accel(10.0), 10.0) == pytest.approx((0.0, 0.0))


@pytest.mark.parametrize("v, a", [(3.0, 1.0), (10.0, 0.5), (20.0, -1.5), (30.0, 0.0)])
def test_map_is_the_models_steady_state(v, a):
    m = VehicleModel(P)
    thr, brk = m.map.pedals_for_accel(a, v)
    m._state = VehicleState(vx=v, throttle=thr, brake=brk, standstill=False)   # lags settled
    s = m.step(ActuatorCommand(0.0, thr, brk))
    assert s.a_x == pytest.approx(a, abs=2e-3)


# -- determinism -----------------------------------------------------------------------------------
def test_runs_are_deterministic():
    def run():
        m = model()
        out = []
        for k in range(1500):
            u = ActuatorCommand(0.2 * math.sin(k * 0.01), 0.5 if k < 800 else 0.0,
                                0.0 if k < 800 else 0.3)
            out.append(m.step(u))
        return out
    assert run() == run()
