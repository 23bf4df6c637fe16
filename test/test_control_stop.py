"""The controlled stop: stale inputs, a lost path, the trajectory's end (opm_control.control:
StopLaw, Controller.request_stop)."""
import math
from functools import lru_cache

import numpy as np
import pytest

from opm_control.control import (Controller, ControllerConfig, Mode, StateEstimate, StopLaw)
from opm_control.control.longitudinal import LongitudinalConfig
from opm_control.control.sim import SimOptions, simulate
from opm_control.opm import preset
from opm_control.planning import Route
from opm_control.planning import routes as R
from opm_control.planning.velocity import VelocityPlanner
from opm_control.vehicle import ActuatorCommand, LongitudinalMap, VehicleModel, VehicleParams

# at rest the rolling resistance (c_rr g = 0.118 m/s^2) vanishes in one model step: the 10 Hz
# sample that holds the moment of rest sees that step as jerk unless the throttle cancels it
# (docs/controller.md); with no speed measurement at all the stop cannot know when that is
ROLLING_STEP_JERK = 0.012 * 9.81 / 0.1 * 1.5


@lru_cache(maxsize=None)
def profile(name):
    pieces = R.straight(250) + R.turn(-90, 25, 12) + R.straight(80)
    g = R.integrate(pieces, step=1.0)
    return VelocityPlanner().plan(Route.from_samples(g["x"], g["y"]), preset(name))


def test_stop_law_is_jerk_limited_and_ends_without_deceleration():
    """Ideal actuators: v' = a; the law's a(t) from +0.8 m/s^2 at 12 m/s to rest."""
    o = preset("cautious")
    law = StopLaw(LongitudinalMap(VehicleParams.load()), LongitudinalConfig(), 0.02)
    law.start(0.8, 12.0)
    v, a_hist = 12.0, []
    for _ in range(3000):
        _, _, a, dbg = law.step(v, o)
        if dbg["stop_phase"] == "hold":
            break
        a_hist.append(a)
        v = max(v + a * 0.02, 0.0)
    a_hist = np.array(a_hist)
    assert law.stopped and v == 0.0
    assert np.abs(np.diff(a_hist)).max() / 0.02 <= o.j_x_max * 1.0001
    assert a_hist.min() >= o.a_x_min
    assert abs(a_hist[-1]) < 0.1                  # comes to rest with ~no deceleration left


def test_stop_law_holds_the_brake_gently_at_rest():
    o = preset("aggressive")
    law = StopLaw(LongitudinalMap(VehicleParams.load()), LongitudinalConfig(), 0.02)
    law.start(0.0, 0.0)
    brakes = [law.step(0.0, o, standstill=True)[1] for _ in range(200)]
    assert brakes[-1] == pytest.approx(LongitudinalConfig().hold_brake)
    assert np.all(np.diff(brakes) >= 0)


@pytest.mark.parametrize("kinds,reason", [(("pose",), "pose_stale"),
                                          (("imu", "wheel_speeds", "steering", "pedals",
                                            "pose"), "speed_stale")])
def test_stale_inputs_bring_the_car_to_rest_within_the_opm(kinds, reason):
    o = preset("cautious")
    t_stale = 2.0 + 20.0                            # at ~10 m/s on the straight
    res = simulate(profile("cautious"), o, SimOptions(stale_from=t_stale, stale_kinds=kinds),
                   config=ControllerConfig.load())
    assert res.stop_reason == reason
    after = res.t >= t_stale
    assert res.v[after][0] > 8.0 and res.v[-1] == 0.0
    # 10 m/s at <= 0.9 m/s^2, jerk-limited (blind: the predicted rest is held at the creep
    # deceleration until a car still rolling within the prediction's uncertainty stands)
    assert res.t[-1] - t_stale < (20.0 if kinds == ("pose",) else 21.5)
    assert res.a_x[after].min() >= o.a_x_min * 1.001
    assert np.abs(res.a_y[after]).max() < 0.1      # kept straight
    moving = after & (res.v > 0.05)
    rest_sample = after & (res.v <= 0.05)
    assert np.all(np.abs(res.j_x[moving]) <= o.j_x_max * 1.01)
    if kinds == ("pose",):
        # the speed is known: the approach curve and the hand-over to the throttle take the
        # car to rest inside the OPM's jerk, the moment of rest included
        assert np.all(np.abs(res.j_x[rest_sample]) <= o.j_x_max)
        assert np.abs(res.e_y[after]).max() < 0.15  # dead-reckoned pose, 100 m
    else:
        # nothing measured: open-loop stop on the predicted speed; the car comes to rest on
        # the creep deceleration (0.15 m/s^2), not on a brake ramping onto a rolling car
        assert np.abs(res.e_y[after]).max() < 0.15
        assert np.all(np.abs(res.j_x[rest_sample]) <= 2.0)


def test_the_trajectory_end_is_a_stop_and_the_car_stays():
    o = preset("road_test")
    res = simulate(profile("road_test"), o, SimOptions(use_estimator=False))
    assert res.stop_reason == "trajectory_end"
    assert res.modes[-1] == Mode.STOPPED
    assert not math.isnan(res.travel_time)
    assert res.s[-1] == pytest.approx(profile("road_test").s[-1], abs=0.5)


def test_request_stop_latches_and_resume_releases():
    ctl = Controller(ControllerConfig.load(), VehicleParams.load())
    ctl.set_opm(preset("road_test"))
    ctl.set_trajectory(profile("road_test"))
    est = StateEstimate(t=0.0, x=0.0, y=0.0, yaw=0.0, standstill=True)
    out = ctl.step(est, 0.0)
    assert out.mode == Mode.TRACKING and not out.stop_request
    ctl.request_stop("operator")
    out = ctl.step(est, 0.02)
    assert out.stop_request and out.stop_reason == "operator" and out.throttle == 0.0
    assert ctl.mode == Mode.STOPPED                 # at rest already: holds the brake
    ctl.resume()
    assert ctl.step(est, 0.04).mode == Mode.TRACKING


def test_stale_estimate_stops_and_no_trajectory_holds():
    ctl = Controller(ControllerConfig.load(), VehicleParams.load())
    est = StateEstimate(t=0.0, standstill=True)
    out = ctl.step(est, 0.0)
    assert out.mode == Mode.IDLE and out.brake > 0.0 and out.throttle == 0.0
    ctl.set_opm(preset("road_test"))
    ctl.set_trajectory(profile("road_test"))
    est = StateEstimate(t=1.0, vx=5.0, pose_age=1.0)
    out = ctl.step(est, 1.0)
    assert out.mode == Mode.STOPPING and out.stop_reason == "pose_stale"
    assert out.accel_request <= 0.0


@lru_cache(maxsize=None)
def straight(name, length=200.0):
    g = R.integrate(R.straight(length), step=1.0)
    return VelocityPlanner().plan(Route.from_samples(g["x"], g["y"]), preset(name))


@lru_cache(maxsize=None)
def stop_run(name, use_estimator=True):
    return simulate(straight(name), preset(name),
                    SimOptions(use_estimator=use_estimator, hold_after_stop=5.0),
                    config=ControllerConfig.load())


@pytest.mark.parametrize("use_estimator", [True, False])
@pytest.mark.parametrize("name", ["cautious", "aggressive"])
def test_a_stop_from_speed_comes_to_rest_inside_the_jerk_limit_and_stays(name, use_estimator):
    """Rest -> speed -> rest on the model: every 10 Hz jerk sample of the stop, the one that
    holds the moment of rest included, inside the OPM (the rolling resistance vanishes at
    rest; the stop hands the brake over to the throttle, which holds the drive just below
    it, so the car comes to rest with almost no deceleration left); then 5 s at rest without
    creeping, at the end of the route and not past it."""
    o = preset(name)
    res = stop_run(name, use_estimator)
    moving = np.flatnonzero(res.v > 0.0)
    rest = moving[-1] + 1                                # first sample at rest at the end
    stop = slice(int(np.argmin(res.a_x)), None)          # from the hardest braking on
    assert np.abs(res.j_x[stop]).max() <= o.j_x_max
    assert abs(res.a_x[rest - 1]) <= 0.1 * o.j_x_max     # ~no deceleration left at rest
    # at rest it stays: 5 s, no creep, brake held
    assert res.t[-1] - res.t[rest] >= 4.9
    assert np.all(res.v[rest:] == 0.0)
    assert np.ptp(res.s[rest:]) < 1e-9
    assert res.modes[-1] == Mode.STOPPED
    # at the end of the route, within the tolerance and not rolled past it
    end = straight(name).s[-1]
    assert -0.5 < res.s[-1] - end <= 0.0


def test_stop_law_on_the_model_ends_with_the_drive_below_rolling_resistance():
    """The stop law alone on the vehicle model (true speed and pedal positions): from 3 m/s
    the brake hands over to the throttle; at rest the drive force is just below the rolling
    resistance (m a_f), the 10 Hz jerk stays inside the OPM through the moment of rest, and
    the car does not move again while the brake is applied."""
    vpar = VehicleParams.load()
    o = preset("cautious")
    cfg = ControllerConfig.load()
    ctl = Controller(cfg, vpar)
    law = ctl.stop
    m = VehicleModel(vpar)
    m.reset(vx=3.0)
    law.start(0.0, 3.0)
    n_ctl = int(round(cfg.dt / m.dt))
    n_smp = int(round(0.1 / m.dt))
    cmd = ActuatorCommand(0.0, m.state.throttle, m.state.brake)   # holding 3 m/s
    ax, x, drive_at_rest, thr_seen = [], [], None, 0.0
    for k in range(int(20.0 / m.dt)):
        s = m.state
        if k % n_ctl == 0:
            thr, brk, _, _ = law.step(s.vx, o, standstill=s.standstill, thr_act=s.throttle,
                                      brk_act=s.brake)
            ctl.lon.commanded(thr, brk)
            assert thr == 0.0 or brk == 0.0               # never both pedals
            thr_seen = max(thr_seen, thr)
            cmd = ActuatorCommand(0.0, thr, brk)
        if k % n_smp == 0:
            ax.append(s.a_x)
            x.append(s.x)
        if s.standstill and drive_at_rest is None:
            drive_at_rest = s.drive_force
        m.step(cmd)
    ax = np.array(ax)
    jerk = np.diff(ax) / 0.1
    assert thr_seen > 0.0                                 # the throttle took over
    assert np.abs(jerk).max() <= o.j_x_max
    rolling = LongitudinalMap(vpar).rolling_force()
    assert 0.8 * rolling < drive_at_rest < rolling        # cancels it, cannot pull away
    assert law.stopped and m.state.standstill
    assert np.ptp(np.array(x)[-100:]) == 0.0              # 10 s at rest: not a millimetre
    assert m.state.brake > 0.25                           # and the brake is held
