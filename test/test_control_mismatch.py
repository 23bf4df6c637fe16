"""The controller with a car unlike its model (issue 12, item 4; docs/controller.md "A car
unlike its model"): the pose's latency learnt and compensated, the understeer and the steering
lag learnt online. The whole set is measured by bench/closed_loop.py --mismatch."""
import math
from collections import deque
from dataclasses import replace

import numpy as np
import pytest

from opm_control.control import ControllerConfig, StateEstimator
from opm_control.control.controller import Controller
from opm_control.control.lateral import BicycleParams, LateralController
from opm_control.control.sim import SimOptions, simulate
from opm_control.opm import preset
from opm_control.planning import Route
from opm_control.planning import routes as R
from opm_control.planning.velocity import VelocityPlanner
from opm_control.vehicle import ActuatorCommand, SensorSuite, VehicleModel, VehicleParams
from opm_control.vehicle.mismatch import Mismatch


def drive(pose_delay, estimate_latency=True, seconds=40.0):
    """The model weaving at 8-14 m/s, its sensors into the estimator, the pose pose_delay s
    late (stamped on arrival). Returns the estimator and (t, position error) at 10 Hz."""
    p = VehicleParams.load()
    cfg = ControllerConfig.load().estimator
    cfg = replace(cfg, pose_latency_estimate=estimate_latency)
    m = VehicleModel(p)
    m.reset(vx=8.0)
    sens = SensorSuite(p, seed=3)
    est = StateEstimator(p, cfg)
    late = deque()
    errs = []
    for k in range(int(seconds / m.dt)):
        t = k * m.dt
        s = m.state
        if k % 2 == 0:
            i = sens.imu.measure(s)
            est.imu(t, i.a_x, i.a_y, i.yaw_rate)
            est.steering(t, sens.steering.measure(s).road_wheel_angle)
        if k % 4 == 0:
            w = sens.wheel_speed.measure(s)
            est.wheel_speeds(t, w.fl, w.fr, w.rl, w.rr)
        if k % 10 == 0:
            late.append((t + (pose_delay if k else 0.0), sens.gnss.measure(s)))
        while late and late[0][0] <= t + 1e-9:
            g = late.popleft()[1]
            est.pose(t, g.x, g.y, g.yaw, g.vx, g.vy, g.yaw_rate)
        if k % 20 == 0:
            e = est.estimate(t)
            errs.append((t, math.hypot(e.x - s.x, e.y - s.y)))
        cmd = ActuatorCommand(0.06 * math.sin(t / 1.5), 0.25 + 0.15 * math.sin(t / 4.0), 0.0)
        m.step(cmd)
    return est, np.array(errs)


def rms(a):
    return float(np.sqrt(np.mean(np.square(a))))


def test_a_late_pose_is_found_and_compensated():
    est, err = drive(0.05)
    assert est.pose_latency == pytest.approx(0.05, abs=0.005)
    late = err[err[:, 0] > 15.0, 1]
    _, err_off = drive(0.05, estimate_latency=False)
    late_off = err_off[err_off[:, 0] > 15.0, 1]
    assert rms(late) < 0.03                        # (2 cm fixes at 20 Hz, 50 ms late)
    assert rms(late_off) > 3 * rms(late)          # 50 ms at 8-14 m/s: decimetres


def test_a_timely_pose_gets_no_latency():
    est, err = drive(0.0)
    assert est.pose_latency == 0.0
    assert rms(err[err[:, 0] > 15.0, 1]) < 0.02


def test_steering_lag_learnt_from_the_angle_sensor():
    p = VehicleParams.load()
    cfg = ControllerConfig.load()
    # (off in config/controller.yaml until retuned: the learning itself, switched on)
    lateral = replace(cfg.lateral, adapt_steering_lag=True)
    lat = LateralController(BicycleParams.from_vehicle(p), lateral, cfg.dt)
    tau = 1.5 * p.steering.time_constant
    a = 1.0 - math.exp(-cfg.dt / tau)
    delta = 0.0
    w = np.zeros(lat.n_prev + 1)
    for k in range(1500):
        e_y = 0.3 * math.sin(k * cfg.dt * 1.3)         # something to steer at
        cmd, _ = lat.step(e_y, 0.0, 0.0, 0.0, delta, 10.0, 0.0, w)
        delta += a * (cmd - delta)
    # the prior (config steering_lag_prior_deg_sq) pulls to the nominal 0.1 s: after 30 s of
    # small corrections the estimate is past half-way to the car's 0.15 s
    assert 0.125 < lat.steering_lag <= tau + 0.005


def _turn_route():
    g = R.integrate(R.straight(40) + R.turn(-90, 20, 10) + R.straight(30) + R.turn(90, 20, 10)
                    + R.straight(40), step=1.0)
    return Route.from_polyline(g["x"][::2], g["y"][::2])


@pytest.fixture(scope="module")
def turn():
    return VelocityPlanner().plan(_turn_route(), preset("aggressive"))


def test_understeer_learnt_in_the_first_corner(turn):
    """Mass +20 %, C_f -20 %, C_r +20 % (K x4.3), the true state: the adaptation more than
    halves the lateral error, and the second corner is tracked as the nominal car's."""
    mm = SimOptions(use_estimator=False, mismatch=Mismatch(mass=1.2, cornering_front=0.8,
                                                            cornering_rear=1.2))
    on = ControllerConfig.load()
    off = on.with_(**{"lateral.adapt_understeer": False})
    e_on = simulate(turn, preset("aggressive"), mm, config=on).metrics()["lat_err_max_cm"]
    e_off = simulate(turn, preset("aggressive"), mm, config=off).metrics()["lat_err_max_cm"]
    nominal = simulate(turn, preset("aggressive"), SimOptions(use_estimator=False),
                       config=on).metrics()["lat_err_max_cm"]
    assert e_off > 2 * e_on
    assert e_on < 5.0
    assert nominal < 3.0


@pytest.fixture(scope="module")
def resistance_runs():
    """The turn route, road_test, a car with 1.5 x the drag area and rolling resistance: the
    controller with and without the map offset, and without the car's pedal reports."""
    opm = preset("road_test")
    prof = VelocityPlanner().plan(_turn_route(), opm)
    car = Mismatch(drag=1.5, rolling=1.5)
    out = {}
    for name, adapt, stale in (("on", True, None), ("off", False, None), ("blind", True, 0.0)):
        cfg = ControllerConfig.load().with_(adapt_offset=adapt)
        ctl = Controller(cfg, VehicleParams.load())
        opt = SimOptions(mismatch=car, **({} if stale is None else
                                          {"stale_from": stale, "stale_kinds": ("pedals",)}))
        out[name] = (simulate(prof, opm, opt, config=cfg, controller=ctl), ctl)
    return out



def test_the_map_offset_is_the_cars_extra_resistance(resistance_runs):
    """The estimator's offset d is the extra deceleration of the half more rolling resistance
    and drag (0.059 + 0.004-0.012 m/s^2 at 6-10 m/s), and the controller's map carries it."""
    p = VehicleParams.load()
    rolling = 0.5 * p.resistance.rolling_coefficient * p.chassis.gravity
    _, ctl = resistance_runs["on"]
    assert rolling < ctl.lon.map.offset < rolling + 0.03


def test_with_the_offset_the_car_keeps_to_the_plans_time(resistance_runs):
    """Without the offset the speed loop makes up the extra resistance only once the car is
    late (travel +4.9 % of the plan); with it +1.9 %, and no sample more outside the OPM."""
    on, _ = resistance_runs["on"]
    off, _ = resistance_runs["off"]
    m_on, m_off = on.metrics(), off.metrics()
    assert m_on["travel_time_pct"] < m_off["travel_time_pct"] - 1.5
    assert m_on["travel_time_pct"] < 3.0
    assert m_on["accel_pct"] >= m_off["accel_pct"]


def test_without_pedal_reports_the_offset_is_not_used(resistance_runs):
    """On the controller's own model of the pedals (nominal lags) d carries the lags'
    transients: the map keeps no offset then."""
    _, ctl = resistance_runs["blind"]
    assert ctl.lon.map.offset == 0.0
