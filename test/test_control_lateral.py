"""Lateral control law on the vehicle model (in-process, true state): steady cornering, the
LQR design, a straight line with an offset, constant radius, an S-curve, the limits."""
import math
from dataclasses import replace
from functools import lru_cache

import numpy as np
import pytest

from opm_control.control import (BicycleParams, Controller, ControllerConfig, LateralController,
                                 StateEstimate, steady_cornering)
from opm_control.control.reference import Reference
from opm_control.control.sim import SimOptions, simulate
from opm_control.opm import OPM, preset
from opm_control.planning import Route
from opm_control.planning import routes as R
from opm_control.planning.velocity import VelocityPlanner
from opm_control.vehicle import ActuatorCommand, VehicleModel, VehicleParams


@lru_cache(maxsize=None)
def vp():
    return VehicleParams.load()


@lru_cache(maxsize=None)
def cfg():
    return ControllerConfig.load()


@lru_cache(maxsize=None)
def planner():
    return VelocityPlanner()


def plan(pieces, opm):
    g = R.integrate(pieces, step=1.0)
    return planner().plan(Route.from_samples(g["x"], g["y"]), opm)


@pytest.mark.parametrize("v,radius", [(3.6, 15.0), (7.0, 25.0), (14.0, 60.0), (20.0, 150.0)])
def test_steady_cornering_is_the_models_steady_state(v, radius):
    p = vp()
    c = steady_cornering(BicycleParams.from_vehicle(p), v, 1.0 / radius)
    m = VehicleModel(p)
    m.reset(vx=v * math.cos(c.beta), steering_angle=c.delta)
    drag = c.fyf * math.sin(c.delta) / p.chassis.mass
    for _ in range(2000):                        # 10 s, speed held by the pedals
        s = m.state
        thr, brk = m.map.pedals_for_accel(2.0 * (v - s.speed) + drag, s.speed)
        m.step(ActuatorCommand(c.delta, thr, brk))
    s = m.state
    assert s.speed / s.yaw_rate == pytest.approx(radius, rel=0.005)
    assert math.atan2(s.vy, s.vx) == pytest.approx(c.beta, abs=5e-4)


def test_lqr_design_is_stable_and_its_preview_decays():
    lat = LateralController(BicycleParams.from_vehicle(vp()), cfg().lateral, cfg().dt)
    assert np.all(lat.poles < 1.0)
    # preview gains decay along the horizon: the far end of it matters little (< 5 % from
    # 6 m/s; in slow urban turns the 1.6 s horizon is short and its tail still carries ~10 %)
    kd = np.abs(lat.Kd)
    tail = kd[:, -1] / kd.max(axis=1)
    assert np.all(tail[lat.v_grid >= 6.0] < 0.05)
    assert np.all(tail < 0.16)


def test_straight_line_with_an_offset_converges_without_overshoot():
    p = vp()
    s = np.arange(0.0, 400.01, 1.0)
    v = np.full_like(s, 8.0)
    ref = Reference(s, s, 0 * s, 0 * s, 0 * s, v, 0 * s, s / 8.0)
    ctl = Controller(cfg(), p)
    ctl.set_opm(preset("road_test"))
    ctl.set_reference(ref)
    m = VehicleModel(p)
    m.reset(x=0.0, y=0.30, yaw=0.0, vx=8.0)
    n = int(round(ctl.dt / m.dt))
    cmd = None
    ey, steer = [], []
    for k in range(int(25.0 / m.dt)):
        if k % n == 0:
            est = StateEstimate.from_vehicle_state(m.state)
            out = ctl.step(est, m.state.t)
            cmd = ActuatorCommand(out.steering_angle, out.throttle, out.brake)
            ey.append(m.state.y)
            steer.append(out.steering_angle)
        m.step(cmd)
    ey, steer = np.array(ey), np.array(steer)
    t = np.arange(len(ey)) * ctl.dt
    assert abs(ey[t > 12.0]).max() < 0.01                 # converged to < 1 cm
    assert ey.min() > -0.05                               # overshoot < 1/6 of the offset
    assert np.abs(steer).max() <= math.radians(32.0) + 1e-12
    # the commanded rate stays within the controller's own (speed-dependent) limit
    lim = np.interp(8.0, cfg().lateral.rate_speed, cfg().lateral.rate_unwind)
    assert np.abs(np.diff(steer)).max() <= lim * ctl.dt + 1e-9


def test_constant_radius_tracked_to_a_centimetre():
    prof = plan(R.straight(40) + R.turn(-180, 30, 15) + R.straight(40), preset("road_test"))
    res = simulate(prof, preset("road_test"), SimOptions(use_estimator=False, start_delay=0.0))
    arc = (res.s > 60.0) & (res.s < 120.0)                # well inside the arc
    assert np.abs(res.e_y[arc]).max() < 0.01
    assert np.abs(res.e_y).max() < 0.02
    assert res.metrics()["accel_pct"] == 100.0


def test_s_curve_tracked_within_two_centimetres():
    pieces = R.straight(30) + R.turn(60, 25, 12) + R.turn(-60, 25, 12) + R.straight(30)
    res = simulate(plan(pieces, preset("cautious")), preset("cautious"),
                   SimOptions(use_estimator=False, start_delay=0.0))
    m = res.metrics()
    assert m["lat_err_max_cm"] < 2.0
    assert m["lat_err_rms_cm"] < 0.7


def test_angle_and_rate_limits_hold_for_any_error():
    lat = LateralController(BicycleParams.from_vehicle(vp()), cfg().lateral, cfg().dt)
    w = np.zeros(lat.n_prev + 1)
    out = [lat.step(5.0, 0.0, 0.0, 0.0, 0.0, 10.0, 0.0, w)[0] for _ in range(200)]
    assert max(np.abs(out)) <= math.radians(32.0) + 1e-12
    rate = np.interp(10.0, cfg().lateral.rate_speed, cfg().lateral.rate_windup)
    assert np.abs(np.diff(out)).max() <= rate * cfg().dt + 1e-12
    assert out[-1] < 0                                    # left of the path: steer right


def test_tight_turn_needs_the_controller_not_only_the_feed_forward():
    """Without feedback (K = 0) the same S-curve ends far off the path: the test above can
    fail."""
    pieces = R.straight(30) + R.turn(60, 25, 12) + R.turn(-60, 25, 12) + R.straight(30)
    c = cfg().with_(**{"lateral.q": [1e-6, 1e-6, 1e-6, 1e-6, 0.0], "lateral.r": 1e6,
                       "lateral.q_ff": [1e-6, 1e-6, 1e-6, 1e-6, 0.0], "lateral.r_ff": 1e6})
    res = simulate(plan(pieces, preset("cautious")), preset("cautious"),
                   SimOptions(use_estimator=False, start_delay=0.0), config=c)
    assert res.metrics()["lat_err_max_cm"] > 5.0


@pytest.mark.parametrize("v", [4.0, 6.0, 8.0])
def test_pose_noise_reaches_the_front_tyres_filtered(v):
    """The front axle turns a steering change into lateral force at once (C_f / m = 47 m/s^2
    per rad, several times the steady-state gain at urban speeds), so the estimator's pose
    noise fed straight through the feedback was lateral jerk: 5 mm of white pose noise at
    25 Hz gave 0.32 m/s^3 RMS (1.2 max) of that direct jerk over 0.1 s. Below 12.4 m/s,
    where the direct response exceeds the steady one, the feedback's command passes a
    filter in its design model (and its weight follows the lateral acceleration a
    correction makes: stiffer at low speed, gentler at high)."""
    lat = LateralController(BicycleParams.from_vehicle(vp()), cfg().lateral, cfg().dt)
    rng = np.random.default_rng(1)
    w = np.zeros(lat.n_prev + 1)
    cmds, ey = [], 0.0
    for k in range(1500):
        if k % 2 == 0:
            ey = 0.005 * rng.standard_normal()
        cmds.append(lat.step(ey, 0.0, 0.0, 0.0, 0.0, v, 0.0, w)[0])
    c = np.array(cmds[100:])
    d = (c[5:] - c[:-5]) / 0.1                          # steering rate over 0.1 s samples
    p = lat.p
    direct = p.cf / p.mass * d                          # m/s^3 of lateral jerk at once
    assert np.sqrt(np.mean(direct ** 2)) < 0.2
    assert np.abs(direct).max() < 0.6
    assert np.all(lat.poles < 1.0)


def test_feedback_stiffer_only_below_the_low_speed_knee():
    """The slow S-bends of real roads (2-3.5 m/s) need a stiffer feedback than the one
    weight law r(v) ~ G(v) gives, but from weight_low_speed_mps on the pose noise it passes is
    lateral jerk (the test above): below the knee the feedback's e_y gain is larger than
    without the further fall, from the knee on it is the same gain."""
    c = cfg().lateral
    assert c.r_low_exponent > 0.0
    p = BicycleParams.from_vehicle(vp())
    knee = LateralController(p, c, cfg().dt)
    plain = LateralController(p, replace(c, r_low_exponent=0.0), cfg().dt)
    ratio = []
    for v in (3.5, 3.0, 2.5, 2.0):
        k = int(np.argmin(np.abs(knee.v_grid - v)))
        ratio.append(knee.K[k][0] / plain.K[k][0])
        assert knee.poles[k] < 1.0
    assert ratio[0] > 1.1 and np.all(np.diff(ratio) > 0.1), ratio   # stiffer as v falls
    for v in (c.r_low_speed, 6.0, 13.0, 20.0):
        k = int(np.argmin(np.abs(knee.v_grid - v)))
        assert knee.K[k] == pytest.approx(plain.K[k], rel=1e-9), v
