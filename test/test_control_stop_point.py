"""The stop point: the end of a trajectory that ends at rest. The stop is closed on the
remaining distance (StopLaw distance_target, Controller._stop_point_due), within the OPM while
the car is on plan, beyond it (up to the emergency limits) only where it would otherwise end
past the point; and a heavier car than the controller's model, without pedal feedback, learns
its mass from the controller's own pedal model (docs/controller.md, "The stop point")."""
import math
from functools import lru_cache

import numpy as np
import pytest

from opm_control.control import ControllerConfig, StopLaw
from opm_control.control.longitudinal import (LongitudinalConfig, curve_distance,
                                              stop_distance)
from opm_control.control.sim import SimOptions, simulate
from opm_control.opm import preset
from opm_control.planning import Route
from opm_control.planning import routes as R
from opm_control.planning.velocity import VelocityPlanner
from opm_control.vehicle import LongitudinalMap, VehicleParams

NO_PEDALS = dict(stale_from=-1.0, stale_kinds=("pedals",))   # the stack's default


@lru_cache(maxsize=None)
def turn_route(name):
    g = R.integrate(R.straight(120) + R.turn(-90, 20, 10) + R.straight(120), step=1.0)
    return VelocityPlanner().plan(Route.from_polyline(g["x"][::2], g["y"][::2]), preset(name))


@lru_cache(maxsize=None)
def straight(name):
    g = R.integrate(R.straight(200), step=1.0)
    return VelocityPlanner().plan(Route.from_samples(g["x"], g["y"]), preset(name))


@lru_cache(maxsize=None)
def run(route, name, config=(), **opts):
    prof = (turn_route if route == "turn" else straight)(name)
    res = simulate(prof, preset(name), SimOptions(record_full=True, **opts),
                   config=ControllerConfig.load().with_(**dict(config)))
    return res, float(prof.s[-1] - res.s[-1])       # > 0: short of the stop point


def ideal_stop(law, opm, v0, d0, a0=0.0, distance=True, dt=0.02):
    """The stop law on ideal actuators (v' = a): (distance left at rest, a(t), dt)."""
    law.start(a0, v0)
    v, d, a_hist = v0, d0, []
    for _ in range(int(60.0 / dt)):
        _, _, a, dbg = law.step(v, opm, distance=d if distance else None)
        if dbg["stop_phase"] == "hold":
            break
        a_hist.append(a)
        d -= v * dt
        v = max(v + a * dt, 0.0)
    return d, np.array(a_hist), dt


def test_stop_distance_is_what_the_law_drives():
    """stop_distance() (ramp at the jerk to -p, hold, approach curve) against the law itself
    on ideal actuators, and the curve's own distance."""
    o = preset("cautious")
    law = StopLaw(LongitudinalMap(VehicleParams.load()), LongitudinalConfig(), 0.02)
    cfg = law.cfg
    j = o.j_x_max * (1.0 - cfg.jerk_margin)
    p = -o.a_x_min * (1.0 - cfg.accel_margin)
    k = cfg.stop_approach * j
    for v0, a0 in [(12.0, 0.0), (8.0, -0.3), (3.0, 0.2)]:
        left, _, _ = ideal_stop(law, o, v0, 1000.0, a0, distance=False)
        travelled = 1000.0 - left
        assert stop_distance(v0, a0, p, j, k) == pytest.approx(travelled, rel=0.02, abs=0.05)
    # along the curve: d = a0^3 / (6 k^2)
    assert curve_distance(0.5, k) == pytest.approx(math.sqrt(2 * k * 0.5) ** 3 / (6 * k * k))


def test_the_stop_point_is_met_within_the_opm_when_there_is_room():
    """More room than the OPM's stop needs: the law is the one without a stop point (it
    stops short, as the trajectory's end always did); the same a(t), inside the OPM."""
    o = preset("cautious")
    law = StopLaw(LongitudinalMap(VehicleParams.load()), LongitudinalConfig(), 0.02)
    left_free, a_free, _ = ideal_stop(law, o, 10.0, 1000.0, distance=False)
    need = 1000.0 - left_free
    left, a_hist, dt = ideal_stop(law, o, 10.0, need + 5.0)
    assert left == pytest.approx(5.0, abs=0.05)
    assert np.array_equal(a_hist, a_free)
    assert a_hist.min() >= o.a_x_min and np.abs(np.diff(a_hist)).max() / dt <= o.j_x_max


@pytest.mark.parametrize("short_m", [1.0, 4.0])
def test_a_stop_point_too_close_for_the_opm_is_met_with_the_emergency_limits(short_m):
    """The OPM's stop would end short_m past the point: the law decelerates more (at most
    a_x_min - stop_point_decel_margin, at the emergency jerk) and ends at the point, not
    past it. Before, the stop had no distance at all and ended short_m past."""
    o = preset("cautious")
    cfg = LongitudinalConfig()
    law = StopLaw(LongitudinalMap(VehicleParams.load()), cfg, 0.02)
    left_free, _, _ = ideal_stop(law, o, 10.0, 1000.0, distance=False)
    need = 1000.0 - left_free
    left, a_hist, dt = ideal_stop(law, o, 10.0, need - short_m)
    assert -0.05 <= left <= 0.1                      # at the point, not past it
    a_e, j_e = law.emergency_limits(o)
    assert a_e == pytest.approx(-o.a_x_min + cfg.stop_point_decel_margin)
    assert a_hist.min() >= -a_e - 1e-9
    assert a_hist.min() < o.a_x_min * (1.0 - cfg.accel_margin)   # it did need more
    assert np.abs(np.diff(a_hist)).max() / dt <= j_e + 1e-6
    assert abs(a_hist[-1]) < 0.1                     # and still comes to rest softly


def test_on_plan_the_stop_point_never_acts():
    """The nominal car follows the plan's own stop: the stop point law never governs, the
    car ends within the usual 0.1-0.3 m short of the end."""
    for name in ("cautious", "aggressive"):
        res, short = run("turn", name)
        assert res.stop_reason == "trajectory_end"
        assert not any(d.get("stop_point_governs") or d.get("stop_point_early")
                       for d in res.debug)
        assert 0.0 < short < 0.3


def test_heavier_car_without_pedal_feedback_learns_its_mass_and_stops_at_the_end():
    """A 20 % heavier car than the controller's model, no pedal positions from the car (the
    multi-process stack's default): the estimator's mass gain runs on the controller's pedal
    model, so the map is adapted and the car follows the plan. Before: theta never learnt,
    0.83 of every planned deceleration, 3.3 m past the end of this route (5.6 m on the urban
    block), 10 % over the plan's time."""
    o = preset("cautious")
    res, short = run("turn", "cautious", mass_factor=1.2, **NO_PEDALS)
    m = res.metrics()
    assert res.stop_reason == "trajectory_end"
    assert 0.0 <= short < 0.3
    assert m["accel_pct"] >= 99.5 and m["jerk_pct_truth"] >= 99.0
    assert m["travel_time_pct"] < 3.5
    assert m["lat_err_max_cm"] < 5.0
    assert res.a_x.min() >= o.a_x_min


def test_an_unmodelled_actuator_delay_does_not_carry_the_car_past_the_stop_point():
    """50 ms of actuator dead time the controller does not know, aggressive (the plan brakes
    at 97.5 % of the OPM's deceleration to the end): the car falls 0.2-0.3 m/s behind the
    plan's braking and the OPM's own stop no longer fits; the distance-closed stop takes
    over and decelerates up to 0.1 m/s^2 beyond the OPM instead of rolling 0.63 m past the
    end (before)."""
    o = preset("aggressive")
    res, short = run("straight", "aggressive", extra_delay=0.05)
    assert res.stop_reason == "trajectory_end"
    assert 0.0 <= short < 0.3
    a_e = -o.a_x_min + LongitudinalConfig().stop_point_decel_margin
    assert res.a_x.min() >= -a_e
    assert any(d.get("stop_point_early") for d in res.debug)


def test_a_car_behind_the_plans_braking_still_reaches_the_stop_point():
    """A car slower than the plan where it is, in the plan's final braking (here: 20 % lighter
    than the map and not adapted, so it brakes 25 % harder than asked): the plan's
    deceleration applied as it is took it to rest where the plan still had v_ref^2 - v^2 to
    go, and there it stood braking for good, in tracking, its plan clock stalled (before:
    6.8 m short of the end, never finished; the same after a change of OPM in the
    multi-process drive, 2.6 m short). Braking by (v / v_ref)^2 of the plan's, it reaches
    the end."""
    res, short = run("turn", "cautious", config=(("adapt_mass", False),), mass_factor=0.8)
    assert res.stop_reason == "trajectory_end"
    assert res.modes[-1].value == "stopped"
    assert 0.0 <= short < 0.5
