"""The steering-rate constraint of the velocity planner (issue 12): on a corner at the car's
smallest rounding radius with short clothoids, an aggressive plan keeps the steady-state
steering rate within the safety layer's limit at its speed, measured independently from the
output (x, y, v, t only, here with forward differences of its own); without the constraint
the same plan exceeds it, so the test can fail."""
from dataclasses import replace

import numpy as np
import pytest

from opm_control.opm import preset
from opm_control.planning import check, routes
from opm_control.planning.errors import PlanningError
from opm_control.planning.route import Route
from opm_control.planning.vehicle_limits import SteeringLimits, default_steering_limits
from opm_control.planning.velocity import PlannerConfig, VelocityPlanner
from opm_control.paths import config_path

STEER = default_steering_limits()


def corner_route(radius: float = 6.1, clothoid: float = 3.0) -> Route:
    pieces = routes.straight(60.0) + routes.turn(90.0, radius, clothoid) + routes.straight(60.0)
    g = routes.sample(routes.integrate(pieces, step=0.01), 1.0)
    return Route.from_samples(g["x"], g["y"])


def rate_excess_pct(p, steering: SteeringLimits) -> float:
    """Worst |steering rate| over its limit (percent, <= 0 held), from s, x, y, v, t only:
    curvature as the change of chord heading per metre (not check.py's circle through three
    points), its derivative as a central difference over two steps, a_x = dv/dt per step
    averaged to the sample."""
    s, x, y, v, t = (np.asarray(c, float) for c in (p.s, p.x, p.y, p.v, p.t))
    # samples at least 5 cm apart (the graded ends at rest are millimetres apart, where a
    # heading from x, y is rounding noise and the speed is nearly zero)
    keep = [0]
    for i in range(1, len(s)):
        if s[i] - s[keep[-1]] >= 0.05:
            keep.append(i)
    s, x, y, v, t = (c[keep] for c in (s, x, y, v, t))
    ds, dt = np.diff(s), np.diff(t)
    hd = np.unwrap(np.arctan2(np.diff(y), np.diff(x)))
    k = np.diff(hd) / (0.5 * (ds[:-1] + ds[1:]))          # at samples 1..n-1
    sk = s[1:-1]
    dk = (k[2:] - k[:-2]) / (sk[2:] - sk[:-2])            # at samples 2..n-2
    ax_step = np.diff(v) / dt
    ax = 0.5 * (ax_step[1:] + ax_step[:-1])[1:-1]
    vv = v[2:-2]
    rate = steering.rate(vv, k[1:-1], dk, ax)
    return float(100.0 * (np.max(np.abs(rate) / steering.max_rate(vv)) - 1.0))


def continuous_rate_excess_pct(p, route: Route, steering: SteeringLimits) -> float:
    """Worst |steering rate| over its limit (percent) on the continuous path: the plan's own
    model between its samples (a_x linear in s, v^2 quadratic) every 5 cm, with the route's
    curvature and its derivative there (Route.curvature_continuous). Between the samples a
    clothoid's curvature changes faster than their differences show (here the spline through
    1 m samples of the 3 m clothoid also overshoots its dkappa/ds by ~10 % at the ends)."""
    s, v, a = (np.asarray(c, float) for c in (p.s, p.v, p.a_x))
    sf = np.arange(s[0], s[-1], 0.05)
    k = np.clip(np.searchsorted(s, sf, side="right") - 1, 0, len(s) - 2)
    sig, h, da = sf - s[k], s[k + 1] - s[k], a[k + 1] - a[k]
    vf = np.sqrt(np.maximum(v[k] ** 2 + 2 * a[k] * sig + da * sig ** 2 / h, 0.0))
    kf, dkf = route.curvature_continuous(sf)
    rate = steering.rate(vf, kf, dkf, a[k] + da * sig / h)
    return float(100.0 * (np.max(np.abs(rate) / steering.max_rate(vf)) - 1.0))


@pytest.fixture(scope="module")
def corner():
    return corner_route()


def test_tight_corner_aggressive_holds_steering_rate(corner):
    opm = preset("aggressive")
    with_st = VelocityPlanner(PlannerConfig(steering=STEER)).plan(corner, opm)
    without = VelocityPlanner(PlannerConfig()).plan(corner, opm)
    # the plan without the constraint needs more steering rate than the car may use ...
    assert rate_excess_pct(without, STEER) > 10.0
    assert check.check_profile(without.s, without.x, without.y, without.v, without.t, opm,
                               steering=STEER)["steering_rate"] > 10.0
    # ... the plan with it does not (both independent measurements), and on the continuous
    # path it binds: not a blanket slow-down (measured on the 1 m samples the rate is 14 %
    # under its limit, which the samples' differences do not see; the plan without the
    # rows is 21 % over it there)
    assert rate_excess_pct(with_st, STEER) <= 1.0
    viol = with_st.violations()
    assert viol["steering_rate"] <= 0.5
    assert -5.0 < continuous_rate_excess_pct(with_st, corner, STEER) <= 1.0
    assert continuous_rate_excess_pct(without, corner, STEER) > 10.0
    assert all(val <= 0.5 for key, val in viol.items() if key != "t_consistency")
    assert with_st.travel_time_s > without.travel_time_s
    # slower only around the corner
    far = (with_st.s < 30.0) | (with_st.s > with_st.s[-1] - 30.0)
    assert np.allclose(with_st.v[far][:5], without.v[far][:5], atol=0.05)
    assert with_st.info["violations_pct"]["steering_rate"] <= 0.5   # the verify step saw it


def test_verify_refuses_a_profile_over_the_steering_rate(corner):
    # planned without the constraint but checked against the car: the check must see it
    p = VelocityPlanner(PlannerConfig()).plan(corner, preset("aggressive"))
    p.steering = STEER
    assert p.violations()["steering_rate"] > 10.0


def test_synthetic_block_rarely_binds():
    urban = Route.from_csv(config_path("routes/urban_block.csv"), closed=True)
    opm = preset("aggressive")
    # the steering rate alone (without the body-frame jerk headroom, measured below)
    rate_only = replace(STEER, cg_to_rear=0.0, slip_speed_gain=0.0)
    a = VelocityPlanner(PlannerConfig(steering=rate_only)).plan(urban, opm)
    b = VelocityPlanner(PlannerConfig()).plan(urban, opm)
    assert a.violations()["steering_rate"] <= 0.0
    assert abs(a.travel_time_s / b.travel_time_s - 1.0) < 1e-3
    # the room for the body-frame jerks costs little on R >= 15 m turns
    c = VelocityPlanner(PlannerConfig(steering=STEER)).plan(urban, opm)
    assert c.violations()["steering_rate"] <= 0.0
    assert 0.0 <= c.travel_time_s / b.travel_time_s - 1.0 < 0.01


@pytest.mark.parametrize("rest_grade", [False, True])
def test_body_frame_headroom_lowers_the_jerk_bounds_in_tight_turns_only(rest_grade):
    """The side-slip terms of the body-frame jerks (VelocityPlanner._body_frame_headroom):
    the planned path-frame j_x and j_y keep that much below the bounds in a R 6.1 m corner,
    and a car without a CG offset plans as before. (With 3 m clothoids, cautious, the NLP
    runs out of iterations: docs/planner.md.)"""
    route = corner_route(radius=6.1, clothoid=5.0)
    opm = preset("cautious")
    off = VelocityPlanner(PlannerConfig(steering=replace(STEER, cg_to_rear=0.0),
                                        rest_grade=rest_grade)).plan(route, opm)
    on = VelocityPlanner(PlannerConfig(steering=STEER, rest_grade=rest_grade)).plan(route, opm)
    assert on.travel_time_s > off.travel_time_s
    s, v, k = on.s, on.v, on.curvature
    dk = np.gradient(k, s)
    b = np.abs(STEER.slip_per_curvature(v))
    body_jx = np.abs(on.j_x) + 2.0 * b * v ** 3 * np.abs(k * dk)
    body_jy = np.abs(on.j_y) + b * v * opm.a_x_max * np.abs(dk)
    assert np.max(body_jx) <= opm.j_x_max and np.max(body_jy) <= opm.j_y_max
    assert STEER.slip_per_curvature(0.0) == pytest.approx(STEER.cg_to_rear)
    assert STEER.slip_per_curvature(12.9) == pytest.approx(0.0, abs=0.02)


def test_check_measures_the_rate_of_a_clothoid():
    # a clothoid kappa = c s at constant speed v: rate = v (L + K v^2) c, a_x = 0
    c, v = 0.01, 4.0
    g = routes.integrate([routes.Piece(40.0, 0.0, 0.4)], step=0.001)
    g = routes.sample(g, 0.5)
    s = g["s"]
    t = s / v
    m = check.measure(s, g["x"], g["y"], np.full(len(s), v), t, steering=STEER)
    want = v * (STEER.wheelbase + STEER.understeer_gradient * v * v) * c
    assert np.allclose(m["steering_rate"][2:-2], want, rtol=2e-3)
    assert np.allclose(m["steering_rate_max"], STEER.max_rate(v))


def test_config_rejects_a_bad_steering():
    with pytest.raises(PlanningError):
        VelocityPlanner(PlannerConfig(steering="fast"))
