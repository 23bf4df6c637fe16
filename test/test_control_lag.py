"""The pedals' lags learnt online (control/lag.py; issue 12 item 4: actuator lags x1.5)."""
import math

import numpy as np

import pytest

from opm_control.control import ControllerConfig
from opm_control.control.controller import Controller
from opm_control.control.lag import LagEstimator, LagEstimatorConfig
from opm_control.control.sim import SimOptions, simulate
from opm_control.opm import preset
from opm_control.planning import Route
from opm_control.planning import routes as R
from opm_control.planning.velocity import VelocityPlanner
from opm_control.vehicle import VehicleParams
from opm_control.vehicle.mismatch import Mismatch


def pedal_run(tau_true, tau_nominal, seconds=120.0, quantum=1e-3, report=True, amp=1.0):
    """A first-order pedal driven by a smooth command at 50 Hz, reported quantised."""
    est = LagEstimator(tau_nominal)
    p = u = 0.0
    dt = 0.02
    for k in range(int(seconds / dt)):
        t = k * dt
        est.update(t, u, round(p / quantum) * quantum if report else None)
        p += (u - p) * (1.0 - math.exp(-dt / tau_true))
        u = max(0.0, amp * (0.08 * math.sin(t / 3.0) + 0.05 * math.sin(t / 1.1)))
    return est


@pytest.mark.parametrize("tau_true, tau_nominal", [(0.375, 0.25), (0.9, 0.6), (0.6, 0.6)])
def test_the_lag_is_found_from_quantised_reports(tau_true, tau_nominal):
    est = pedal_run(tau_true, tau_nominal)
    assert est.estimate() == pytest.approx(tau_true, rel=0.1)


def test_no_estimate_without_reports_or_without_excitation():
    assert pedal_run(0.375, 0.25, report=False).estimate() is None
    quiet = pedal_run(0.375, 0.25, amp=0.1)        # the command never leaves the position
    assert quiet.windows == 0 and quiet.estimate() is None


def test_no_estimate_before_enough_windows():
    est = LagEstimator(0.25, LagEstimatorConfig(min_windows=1000))
    p = 0.0
    for k in range(3000):
        u = 0.2 if (k // 50) % 2 else 0.0
        est.update(k * 0.02, u, p)
        p += (u - p) * (1.0 - math.exp(-0.02 / 0.375))
    assert 0 < est.windows < 1000 and est.estimate() is None


@pytest.fixture(scope="module")
def lag_runs():
    """The turn route, cautious, a car whose throttle and brake lag 1.5 x the model: the
    controller with and without learning the lags, and without the car's pedal reports."""
    g = R.integrate(R.straight(40) + R.turn(-90, 20, 10) + R.straight(30) + R.turn(90, 20, 10)
                    + R.straight(40), step=1.0)
    route = Route.from_polyline(g["x"][::2], g["y"][::2])
    opm = preset("cautious")
    prof = VelocityPlanner().plan(route, opm)
    car = Mismatch(powertrain_lag=1.5, brake_lag=1.5)
    out = {}
    for name, adapt, blind in (("on", True, False), ("off", False, False),
                               ("blind", True, True)):
        cfg = ControllerConfig.load().with_(**{"longitudinal.adapt_lags": adapt})
        ctl = Controller(cfg, VehicleParams.load())
        opt = SimOptions(mismatch=car, **({"stale_from": 0.0, "stale_kinds": ("pedals",)}
                                          if blind else {}))
        out[name] = (simulate(prof, opm, opt, config=cfg, controller=ctl), ctl)
    return out


def test_the_controller_learns_both_lags(lag_runs):
    p = VehicleParams.load()
    _, ctl = lag_runs["on"]
    assert ctl.lon.tau_t == pytest.approx(1.5 * p.powertrain.time_constant, rel=0.05)
    assert ctl.lon.tau_b == pytest.approx(1.5 * p.brake.time_constant, rel=0.05)


def _moving(res) -> slice:
    """The samples from the start to the last one before the car is at rest at the end."""
    rest = np.flatnonzero(np.asarray(res.v) <= 0.0)
    rest = rest[rest > int(np.argmax(np.asarray(res.v) > 0.0))]
    return slice(0, int(rest[0]) if rest.size else len(res.v))


def test_with_the_learnt_lags_the_car_stays_inside_the_opm(lag_runs):
    """Without: the brake commanded for a lag it does not have, 19 % of the samples outside
    the acceleration box; with: at least 98.5 %, and no j_x peak over 2.5 m/s^3 while the car
    moves. The sample at which it comes to rest: the next test."""
    on, _ = lag_runs["on"]
    off, _ = lag_runs["off"]
    m_on, m_off = on.metrics(), off.metrics()
    assert m_off["accel_pct"] < 90.0 and m_on["accel_pct"] >= 98.5
    assert np.abs(on.j_x[_moving(on)]).max() < 2.5


@pytest.mark.xfail(strict=True, reason="open (docs/controller.md, Shortfalls): on a car whose "
                   "pedals lag 1.5 x the model the stop law reaches rest with 0.39 m/s^2 of "
                   "deceleration left: 3.9 m/s^3 in the sample of rest with the learnt lags, "
                   "5.1 without (lags 1.3 x: 2.4; 1.7 x: 1.4)")
def test_with_the_learnt_lags_the_car_comes_to_rest_without_a_jolt(lag_runs):
    on, _ = lag_runs["on"]
    assert on.metrics()["max_abs_j_x"] < 2.5


def test_without_pedal_reports_the_lags_stay_nominal(lag_runs):
    cfg = ControllerConfig.load().longitudinal
    _, ctl = lag_runs["blind"]
    assert (ctl.lon.tau_t, ctl.lon.tau_b) == (cfg.tau_throttle, cfg.tau_brake)
    assert ctl.lags[0].windows == ctl.lags[1].windows == 0
