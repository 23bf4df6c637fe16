"""State estimator (filterpy): synthetic signals with known jerk, standstill calibration, the
pedal-map aid and its gain on the vehicle model, the pose filter."""
import math
from dataclasses import replace
from functools import lru_cache

import numpy as np
import pytest

from opm_control.control import ControllerConfig, StateEstimator
from opm_control.vehicle import ActuatorCommand, SensorSuite, VehicleModel, VehicleParams


@lru_cache(maxsize=None)
def vp():
    return VehicleParams.load()


def est_cfg(**changes):
    return replace(ControllerConfig.load().estimator, **changes)


def jerk_profile(t):
    """Known jerk: +-0.6 m/s^3 plateaus (a bang-bang comfort profile, as the planner's) seen
    through a 0.25 s lag (a car's jerk is the rate of a lagged actuator force, it does not
    jump), plus a slow sine."""
    cmd = np.where((t % 8.0) < 2.0, 0.6, np.where((t % 8.0) < 4.0, -0.6, 0.0))
    dt = t[1] - t[0]
    k = 1.0 - math.exp(-dt / 0.25)
    j = np.empty_like(cmd)
    acc = 0.0
    for i, c in enumerate(cmd):
        acc += k * (c - acc)
        j[i] = acc
    return j + 0.3 * np.sin(2 * math.pi * t / 5.0)


def synthetic_run(noise=0.05, bias=0.0, seed=1, duration=60.0):
    """Straight line, known a_x(t) (integrated jerk), IMU at 100 Hz (noise, bias), wheel speeds
    at 50 Hz. No pedal positions: the filter runs on its constant-jerk model alone, with the
    white-snap intensity for this signal (the car's config value assumes the pedal-map aid)."""
    rng = np.random.default_rng(seed)
    dt = 0.005
    t = np.arange(0.0, duration, dt)
    j = jerk_profile(t)
    a = np.cumsum(j) * dt
    a -= a.mean() - 0.05                           # keep the speed positive
    v = 8.0 + np.cumsum(a) * dt
    est = StateEstimator(vp(), est_cfg(accel_noise=max(noise, 1e-3), snap_psd_x=0.1))
    out_t, out_j, out_a, imu_a = [], [], [], []
    for k, tk in enumerate(t):
        if k % 2 == 0:
            z = a[k] + bias + noise * rng.standard_normal()
            est.imu(tk, z, 0.0, 0.0)
            last = z
        if k % 4 == 0:
            w = v[k] + 0.01 * rng.standard_normal(4)
            est.wheel_speeds(tk, *w)
        if k % 20 == 0:
            e = est.estimate(tk)
            out_t.append(tk)
            out_j.append(e.j_x)
            out_a.append(e.a_x)
            imu_a.append(last)
    out_t = np.array(out_t)
    # truth: the mean jerk over the 0.1 s centred on each sample
    true_j = (np.interp(out_t + 0.05, t, a) - np.interp(out_t - 0.05, t, a)) / 0.1
    true_a = np.interp(out_t, t, a)
    return out_t, np.array(out_j), true_j, np.array(out_a), true_a, np.array(imu_a)


def rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


@pytest.mark.parametrize("noise", [0.05, 0.2])
def test_jerk_beats_numeric_differentiation_fivefold(noise):
    t, j_est, j_true, _, _, imu = synthetic_run(noise=noise)
    keep = t > 3.0                                  # after the filter has converged
    baseline = np.diff(imu, prepend=imu[0]) / 0.1   # the paper's 10 Hz IMU, differentiated
    e_est, e_base = rms((j_est - j_true)[keep]), rms((baseline - j_true)[keep])
    assert e_base > 0.5 * noise / 0.1               # the baseline really is that bad
    assert e_est < e_base / 5.0


def test_acceleration_estimate_and_bias():
    t, _, _, a_est, a_true, _ = synthetic_run(noise=0.05, bias=0.03)
    keep = t > 10.0                                 # the bias is learnt from the wheel speeds
    assert abs(np.mean((a_est - a_true)[keep])) < 0.01
    assert rms((a_est - a_true)[keep]) < 0.03


def test_standstill_calibrates_the_imu_biases():
    est = StateEstimator(vp(), est_cfg())
    rng = np.random.default_rng(3)
    for k in range(200):                            # 2 s at rest
        tk = 0.01 * k
        est.imu(tk, 0.04 + 0.05 * rng.standard_normal(), -0.02 + 0.05 * rng.standard_normal(),
                math.radians(0.1) + math.radians(0.1) * rng.standard_normal())
        if k % 2 == 0:
            est.wheel_speeds(tk, 0.0, 0.0, 0.0, 0.0)
    e = est.estimate(2.0)
    assert e.standstill
    assert abs(e.a_x) < 0.01 and abs(e.a_y) < 0.01 and abs(e.j_x) < 0.02
    assert e.yaw_rate == pytest.approx(0.0, abs=math.radians(0.03))


def drive_model(mass_factor=1.0, noise=None, seconds=60.0, modelled_delay=None):
    """The vehicle model driven by a pedal and steering sequence, its sensors into the
    estimator; returns the estimator and the true/estimated signals at 10 Hz.
    ``modelled_delay``: no pedal positions from the car; the estimator gets the controller's
    model of them instead (pedals_modelled, 50 Hz), here the true positions that many
    seconds early (the command path's latency, which that model does not know)."""
    p = vp()
    true = p
    if mass_factor != 1.0:
        ch = p.chassis
        true = replace(p, chassis=replace(ch, mass=ch.mass * mass_factor,
                                          yaw_inertia=ch.yaw_inertia * mass_factor))
    if noise is not None:
        true = replace(true, sensors=replace(true.sensors, imu=replace(
            true.sensors.imu, accel_noise_std=noise)))
    m = VehicleModel(true)
    m.reset(vx=0.0)
    sens = SensorSuite(true, seed=7)
    est = StateEstimator(p, est_cfg())
    rows = []

    def command(t):
        tt = t - 2.0
        if tt < 0:
            return ActuatorCommand(0.0, 0.0, 0.3)
        phase = tt % 20.0
        thr = 0.35 if phase < 8.0 else 0.0
        brk = 0.06 if 11.0 < phase < 17.0 else 0.0
        return ActuatorCommand(0.05 * math.sin(tt / 3.0), thr, brk)

    # the controller's model of the pedal positions: its commands through the actuator lags,
    # without the latency of the command path (it runs that much ahead of the car)
    model = [0.0, 0.3]
    e_t = 1.0 - math.exp(-m.dt / p.powertrain.time_constant)
    e_b = 1.0 - math.exp(-m.dt / p.brake.time_constant)
    for k in range(int(seconds / m.dt)):
        t = k * m.dt
        cmd = command(t)
        s = m.state
        if modelled_delay is not None:
            ahead = command(t + modelled_delay)
            model[0] += (ahead.throttle - model[0]) * e_t
            model[1] += (ahead.brake - model[1]) * e_b
            if k % 4 == 0:
                est.pedals_modelled(t, *model)
        if k % 2 == 0:
            imu = sens.imu.measure(s)
            est.imu(t, imu.a_x, imu.a_y, imu.yaw_rate)
            est.steering(t, sens.steering.measure(s).road_wheel_angle)
            if modelled_delay is None:
                est.pedals(t, throttle=round(s.throttle, 3))
        if k % 4 == 0:
            w = sens.wheel_speed.measure(s)
            est.wheel_speeds(t, w.fl, w.fr, w.rl, w.rr)
            if modelled_delay is None:
                est.pedals(t, brake=round(s.brake, 3))
        if k % 10 == 0:
            g = sens.gnss.measure(s)
            est.pose(t, g.x, g.y, g.yaw, g.vx, g.vy, g.yaw_rate)
        if k % 20 == 0:
            rows.append((t, s.a_x, s.a_y, s.x, s.y, est.estimate(t)))
        m.step(cmd)
    return est, rows


def test_model_aided_acceleration_and_mass_gain_on_the_vehicle_model():
    est, rows = drive_model(mass_factor=1.2, seconds=50.0)
    e = rows[-1][5]
    # theta = m_nom / m: the pedals drive a 20 % heavier car 1/1.2 as hard
    assert e.accel_gain == pytest.approx(1 / 1.2, abs=0.02)
    assert e.accel_gain_std < 0.01
    late = [r for r in rows if r[0] > 25.0]
    err_ax = np.array([r[5].a_x - r[1] for r in late])
    err_ay = np.array([r[5].a_y - r[2] for r in late])
    assert rms(err_ax) < 0.01 and rms(err_ay) < 0.02
    # and the pose: dead reckoning between 20 Hz fixes of 2 cm noise
    err_p = np.array([math.hypot(r[5].x - r[3], r[5].y - r[4]) for r in late])
    assert rms(err_p) < 0.012


@pytest.mark.parametrize("latency", [0.0, 0.05])
def test_mass_gain_without_pedal_feedback_from_the_controllers_pedal_model(latency):
    """No pedal positions from the car (the multi-process stack by default): the map aid
    runs on the controller's model of them (its commands through the actuator lags), even
    when that model runs 50 ms ahead of the car (the command path's latency). Without it
    theta was never estimated (its 1-sigma stayed at 0.15, above the controller's 0.01
    gate) and a 20 % heavier car stopped 5.6 m past the end of the urban block."""
    est, rows = drive_model(mass_factor=1.2, seconds=50.0, modelled_delay=latency)
    e = rows[-1][5]
    assert e.throttle is None and e.brake is None        # nothing reported by the car
    assert e.accel_gain == pytest.approx(1 / 1.2, abs=0.02)
    assert e.accel_gain_std < 0.01
    # known to 1 % (the controller's gate) and right once the car has braked as well as
    # driven (the first braking starts at 13 s): one steady force level does not tell theta
    # from the map's offset, and the pedal ramps, where the latency makes the model wrong,
    # count little (modelled_pedal_latency_s)
    e16 = next(r[5] for r in rows if r[0] >= 16.0)
    assert e16.accel_gain_std < 0.01
    assert e16.accel_gain == pytest.approx(1 / 1.2, abs=0.015)
    late = [r for r in rows if r[0] > 25.0]
    assert rms(np.array([r[5].a_x - r[1] for r in late])) < 0.02


def test_reported_pedal_positions_win_over_the_model_and_age_out():
    est = StateEstimator(vp(), est_cfg())
    est.pedals_modelled(0.0, 0.2, 0.0)
    assert est.pedal_positions(0.0) == (0.2, 0.0, False)
    est.pedals(0.0, throttle=0.3, brake=0.0)
    assert est.pedal_positions(0.05) == (0.3, 0.0, True)
    assert est.estimate(0.05).throttle == 0.3
    # older than pedal_timeout_s: the model again, and the estimate reports no positions
    assert est.pedal_positions(0.5) == (0.2, 0.0, False)
    assert est.estimate(0.5).throttle is None


def test_nominal_car_keeps_gain_one_and_heavy_noise_is_tolerated():
    _, rows = drive_model(mass_factor=1.0, noise=0.2, seconds=50.0)
    e = rows[-1][5]
    assert e.accel_gain == pytest.approx(1.0, abs=0.015)
    late = [r for r in rows if r[0] > 20.0]
    assert rms(np.array([r[5].a_x - r[1] for r in late])) < 0.015


def test_pulling_away_is_not_standstill():
    """Wheels still read 0 (encoder resolution) while the throttle already beats the brake:
    the filter must not clamp a = 0 (zero-velocity update) during the launch."""
    est = StateEstimator(vp(), est_cfg())
    est.pedals(0.0, throttle=0.3, brake=0.0)
    est.imu(0.0, 0.5, 0.0, 0.0)
    est.wheel_speeds(0.0, 0.0, 0.0, 0.0, 0.0)
    assert not est.standstill
    est.pedals(0.1, throttle=0.0, brake=0.3)
    est.wheel_speeds(0.1, 0.0, 0.0, 0.0, 0.0)
    assert est.standstill


def test_mean_wheel_speed_is_turned_into_v_x_in_a_turn():
    """/vehicle/twist carries the mean of the four wheels; in a 15 m turn the steered front
    wheels read ~1 % more than v_x."""
    from opm_control.vehicle.sensors import wheel_speeds
    p = vp()
    m = VehicleModel(p)
    m.reset(vx=4.0, steering_angle=0.21)
    for _ in range(400):
        m.step(ActuatorCommand(0.21, m.map.pedals_for_accel(0.0, m.state.speed)[0], 0.0))
    s = m.state
    w = wheel_speeds(s, p.chassis.lf, p.chassis.lr, p.chassis.track_width)
    mean = (w.fl + w.fr + w.rl + w.rr) / 4.0
    assert mean > s.vx * 1.005                     # the naive reading would be biased
    est = StateEstimator(p, est_cfg())
    est.steering(0.0, s.steering_angle)
    est.ly.kf.x[3, 0] = s.yaw_rate                 # the yaw rate the gyro would have given
    for k in range(100):
        est.vehicle_speed(0.02 * k, mean)
    assert est.estimate(2.0).vx == pytest.approx(s.vx, abs=0.01)
