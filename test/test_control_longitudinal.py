"""Longitudinal control law on the vehicle model (in-process, true state): speed steps, the
lag-compensating feed-forward, the pedal allocation, the OPM governors."""
from functools import lru_cache

import numpy as np
import pytest

from opm_control.control import Controller, ControllerConfig, LongitudinalController, StateEstimate
from opm_control.control.lateral import BicycleParams
from opm_control.control.sim import SimOptions, simulate
from opm_control.opm import OPM, preset
from opm_control.planning import Route
from opm_control.planning import routes as R
from opm_control.planning.velocity import VelocityPlanner
from opm_control.vehicle import LongitudinalMap, VehicleParams


@lru_cache(maxsize=None)
def straight_profile(name: str, length: float = 400.0):
    g = R.integrate(R.straight(length), step=1.0)
    return VelocityPlanner().plan(Route.from_samples(g["x"], g["y"]), preset(name))


@lru_cache(maxsize=None)
def _run(name, changes):
    cfg = ControllerConfig.load().with_(**dict(changes))
    return simulate(straight_profile(name), preset(name),
                    SimOptions(use_estimator=False, start_delay=0.0, record_full=True),
                    config=cfg)


def run(name, **changes):
    return _run(name, tuple(sorted(changes.items())))


@pytest.mark.parametrize("name", ["cautious", "aggressive"])
def test_speed_steps_stay_inside_the_opm_and_on_time(name):
    """Rest -> 50 km/h -> rest on a straight: the plan rides the a_x and j_x limits."""
    res = run(name)
    m = res.metrics()
    o = preset(name)
    assert m["accel_pct"] == 100.0
    assert res.a_x.max() <= o.a_x_max and res.a_x.min() >= o.a_x_min
    # every 10 Hz jerk sample inside, the departure from the held brake and the moment of
    # rest (where the rolling resistance vanishes in one step) included
    assert np.all(np.abs(res.j_x) <= o.j_x_max)
    assert abs(m["travel_time_pct"]) < 2.0
    # speed tracking against the (re-timed) plan at the car's position (not in the first and
    # last metres, where the plan's 1 m samples do not resolve the jerk-limited start and
    # stop, and the stop law takes over)
    tracking = (res.s > 3.0) & (res.s < res.s.max() - 3.0)
    err = (res.v - res.v_ref)[tracking]
    assert np.abs(err).max() < 0.2        # aggressive: near full power at 13 m/s
    assert np.sqrt(np.mean(err ** 2)) < 0.05


def test_pedals_never_both():
    res = run("aggressive")
    thr = np.array([d["thr"] for d in res.debug])
    brk = np.array([d["brk"] for d in res.debug])
    assert np.all((thr == 0.0) | (brk == 0.0))
    assert thr.max() > 0.2 and brk.max() > 0.1


def test_lag_compensation_is_what_keeps_the_car_on_the_plan():
    """Without looking ahead by the lags (tau -> 0 in the controller's model) the car lags
    the plan: the acceleration error against the plan grows several-fold."""
    def accel_error(res):
        a_ref = np.array([d["a_req"] - d["a_fb"] for d in res.debug if "a_fb" in d])
        t = np.array([d["t"] for d in res.debug if "a_fb" in d])
        a_true = np.interp(t, res.t, res.a_x)
        return float(np.sqrt(np.mean((a_true - a_ref) ** 2)))
    good = accel_error(run("cautious"))
    bad = accel_error(run("cautious", **{"longitudinal.tau_throttle": 0.02,
                                         "longitudinal.tau_brake": 0.02}))
    assert good < 0.03
    assert bad > 3.0 * good


def test_jerk_governor_bounds_a_speed_error_correction():
    """A large speed error (the plan says 10 m/s, the car stands) does not become a jerk."""
    res = run("cautious", **{"longitudinal.kp": 5.0, "longitudinal.fb_limit": 2.0,
                             "longitudinal.catchup": 2.0})
    o = preset("cautious")
    moving = res.v > 0.05
    assert np.all(np.abs(res.j_x[moving]) <= o.j_x_max * 1.01)
    assert res.a_x.max() <= o.a_x_max


def test_the_pedal_map_is_the_inverse_of_the_vehicles():
    vp = VehicleParams.load()
    lmap = LongitudinalMap(vp)
    lc = LongitudinalController(lmap, BicycleParams.from_vehicle(vp),
                                ControllerConfig.load().longitudinal, 0.02)
    for v in (0.5, 5.0, 12.0, 20.0):
        for a in (-3.0, -0.5, -0.1, 0.0, 0.4, 1.5):
            thr, brk = lc.pedals(lc._long_accel_for(a, v, 0.0), v)
            assert thr == 0.0 or brk == 0.0
            lo, hi = lmap.accel_range(v)
            if lo <= a <= hi:
                assert lmap.accel_for_pedals(thr, brk, v) == pytest.approx(a, abs=1e-9)
    # in a curve the request carries the cornering drag and the side slip
    assert lc._long_accel_for(0.0, 10.0, 1 / 30.0) > 0.0


def test_box_governor_holds_against_feedback():
    """Speed feedback pushing above the plan never takes a_x above the OPM (the governor
    predicts the lagged actuators over the next second)."""
    o = OPM(0.6, -0.6, 1.5, 0.6, 0.6)
    g = R.integrate(R.straight(300.0), step=1.0)
    prof = VelocityPlanner().plan(Route.from_samples(g["x"], g["y"]), o)
    cfg = ControllerConfig.load().with_(**{"longitudinal.kp": 3.0, "longitudinal.catchup": 1.0,
                                           "longitudinal.accel_margin": 0.0})
    res = simulate(prof, o, SimOptions(use_estimator=False, start_delay=0.0), config=cfg)
    assert res.a_x.max() <= o.a_x_max * 1.002
    assert res.a_x.min() >= o.a_x_min * 1.002


@pytest.mark.parametrize("pedals", [True, False])
@pytest.mark.parametrize("name", ["cautious", "aggressive"])
def test_departure_from_the_held_brake_stays_inside_the_jerk_limit(name, pedals):
    """The car stands on the hold brake (0.3: 2.4 m/s^2 worth of force, released through a
    0.25 s lag) when the trajectory comes. The plan waits until the brake's release rate
    is down to m j_x_max while the throttle preloads less than the rolling resistance, so
    the car pulls away with the plan's own jerk, not at the jerk governor's limit, and the
    brake's release cannot add a spike. Without pedal feedback (the car does not report
    EMS/TCS positions) the controller's own pedal model has to know the brake is held: it
    took it for released and pulled against it, 0.9 (cautious) and 2.0 m/s^3 (aggressive)."""
    o = preset(name)
    opts = {} if pedals else {"stale_from": 0.0, "stale_kinds": ("pedals",)}
    res = simulate(straight_profile(name, 200.0), o, SimOptions(**opts),
                   config=ControllerConfig.load())
    first = int(np.argmax(res.v > 0.0))
    departure = slice(max(first - 1, 0), first + 30)     # the first 3 s of motion
    assert np.abs(res.j_x[departure]).max() <= 0.95 * o.j_x_max
    assert res.metrics()["travel_time_pct"] < 4.0


def test_the_controllers_pedal_model_follows_every_command():
    """Idle, the controller holds the brake; its model of the pedal positions (used when the
    car does not report them) knows it."""
    cfg = ControllerConfig.load()
    ctl = Controller(cfg, VehicleParams.load())
    for k in range(100):                                  # 2 s, no trajectory yet
        out = ctl.step(StateEstimate(t=k * ctl.dt, standstill=True), k * ctl.dt)
        assert out.brake == cfg.longitudinal.hold_brake
    thr, brk = ctl.lon.pedal_state(None, None)
    assert thr == 0.0 and brk == pytest.approx(cfg.longitudinal.hold_brake, rel=0.01)
