"""The lane change core (opm_control/planning/lane_change.py, docs/lane_change.md): the path is
curvature-continuous, ends exactly one lane over with the new lane's heading and curvature,
keeps |a_y| and |j_y| at the car's speed inside the OPM (with the margin) for the cautious and
aggressive presets at several speeds, on a straight and in curves; every refusal fires with its
reason. Everything is measured independently from the output x, y (Menger curvature)."""
from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
import pytest

from opm_control.opm import preset
from opm_control.planning import routes
from opm_control.planning.check import menger_curvature
from opm_control.planning.errors import PlanningError
from opm_control.planning.lane_change import (C_A, C_J, REASONS, CarState, LaneChangeConfig,
                                              LaneChangeRefused, LaneState, Manoeuvre,
                                              _P, lane_path, lateral_peaks, locate,
                                              plan_lane_change, stopping_distance)
from opm_control.planning.route import Route

CFG = LaneChangeConfig()     # 3.5 m lanes, 2 of them, the route in lane 0, margin 20 %


def make_route(pieces) -> Route:
    p = routes.sample(routes.integrate(pieces), 1.0)
    return Route.from_samples(p["x"], p["y"])


@pytest.fixture(scope="module")
def straight():
    return make_route(routes.straight(900.0))


@pytest.fixture(scope="module")
def left_curve():
    """100 m straight, a 90 degree left turn of R 400 m (60 m clothoids), 600 m straight."""
    return make_route(routes.straight(100.0) + routes.turn(90.0, 400.0, 60.0)
                      + routes.straight(600.0))


@pytest.fixture(scope="module")
def right_curve():
    """An S: right R 300 m then left R 300 m (40 m clothoids), straights around them."""
    return make_route(routes.straight(100.0) + routes.turn(-40.0, 300.0, 40.0)
                      + routes.turn(40.0, 300.0, 40.0) + routes.straight(500.0))


@pytest.fixture(scope="module")
def tight():
    """A 90 degree left turn of R 30 m (10 m clothoids) between 100 m straights."""
    return make_route(routes.straight(100.0) + routes.turn(90.0, 30.0, 10.0)
                      + routes.straight(300.0))


def car_at(route: Route, s: float, v: float, offset: float = 0.0, age: float = 0.0,
           heading_error: float = 0.0) -> CarState:
    """The car at route arc length s, offset to the left, located from its pose."""
    q = route.sample(np.array([s, s + 0.5]))
    h = float(q["heading"][0])
    x = float(q["x"][0]) - offset * math.sin(h)
    y = float(q["y"][0]) + offset * math.cos(h)
    return locate(route, x, y, h + heading_error, v, age)


def measured(route, change, v, h=0.05, pad=0.0):
    """|a_y| and |j_y| at speed v along the manoeuvre (and pad m either side), from the x, y
    of the path sampled every h m: a_y = v^2 kappa, j_y = v^3 dkappa/dsigma."""
    m = change.manoeuvre
    fine = lane_path(route, change.lanes, m.s_start - pad - h, h)
    sel = fine.s_route <= m.s_end + pad + h
    x, y, sig = fine.x[sel], fine.y[sel], fine.s[sel]
    k = menger_curvature(x, y)[1:-1]
    j = np.diff(k) / np.diff(sig[1:-1])
    return np.abs(v * v * k), np.abs(v ** 3 * j), fine, sel


# -- the geometry -------------------------------------------------------------------------------
def test_the_septic_is_the_bezier_with_four_control_values_per_lane():
    u = np.linspace(0.0, 1.0, 101)
    bern = sum(math.comb(7, k) * u ** k * (1 - u) ** (7 - k) for k in range(4, 8))
    np.testing.assert_allclose(_P(u), bern, atol=1e-12)
    for k in (1, 2, 3):
        assert _P.deriv(k)(0.0) == pytest.approx(0.0) and _P.deriv(k)(1.0) == pytest.approx(0.0)
    uf = np.linspace(0.0, 1.0, 200001)
    assert np.abs(_P.deriv(2)(uf)).max() == pytest.approx(C_A, rel=1e-6)
    assert np.abs(_P.deriv(3)(uf)).max() == pytest.approx(C_J, rel=1e-6)


@pytest.mark.parametrize("which", ["straight", "left_curve", "right_curve"])
@pytest.mark.parametrize("direction", ["left", "right"])
def test_curvature_is_continuous(which, direction, request):
    route = request.getfixturevalue(which)
    v, opm = 12.0, preset("aggressive")
    lanes = LaneState.initial(CFG, lane=0 if direction == "left" else 1)
    s_car = 150.0 if which != "straight" else 300.0
    change = plan_lane_change(route, lanes, car_at(route, s_car, v, lanes.d0), direction, opm,
                              CFG)
    h = 0.05
    _, _, fine, _ = measured(route, change, v, h, pad=2.0)
    k = menger_curvature(fine.x, fine.y)[1:-1]
    dk = np.abs(np.diff(k))
    # no step anywhere: from sample to sample the curvature changes no more than the
    # largest rate the lateral jerk allows (j_y / v^3 per m) over h, with 5 % for the stencil
    bound = change.j_y_budget / v ** 3 * h * 1.05
    assert dk.max() <= bound, (dk.max(), bound)
    # and right at the joins (begin and end of the manoeuvre) the two sides agree
    sr = fine.s_route[1:-1]
    for s_join in (change.manoeuvre.s_start, change.manoeuvre.s_end):
        i = int(np.argmin(np.abs(sr - s_join)))
        assert abs(k[i + 1] - k[i - 1]) <= 2 * bound
    # the heading too: no kink (the chord directions change by kappa * h)
    chord = np.unwrap(np.arctan2(np.diff(fine.y), np.diff(fine.x)))
    assert np.abs(np.diff(chord)).max() <= (np.abs(k).max() + 1e-9) * h * 1.05 + 1e-9


@pytest.mark.parametrize("which", ["straight", "left_curve", "right_curve"])
@pytest.mark.parametrize("direction", ["left", "right"])
def test_it_ends_exactly_one_lane_over_on_the_new_lane(which, direction, request):
    route = request.getfixturevalue(which)
    v = 10.0
    lanes = LaneState.initial(CFG, lane=0 if direction == "left" else 1)
    car = car_at(route, 140.0, v, lanes.d0)
    change = plan_lane_change(route, lanes, car, direction, preset("cautious"), CFG)
    m, path = change.manoeuvre, change.path
    width = CFG.lane_width if direction == "left" else -CFG.lane_width
    assert change.lane_to == change.lane_from + (1 if direction == "left" else -1)
    assert m.d_to - m.d_from == pytest.approx(width, abs=1e-12)
    # offset, its slope and its second derivative at and after the end: exactly the lane's
    after = path.s_route >= m.s_end
    assert after.sum() > 100
    np.testing.assert_allclose(path.offset[after], m.d_to, atol=1e-12)
    for k in (1, 2, 3):
        assert change.lanes.offset(np.array([m.s_end, m.s_end + 50.0]), k) == \
            pytest.approx([0.0, 0.0], abs=1e-12)
    # measured: the path's points after the end lie one lane over (projected on the route),
    # with the route's heading, and the curvature of the new lane (the offset curve)
    for i in np.nonzero(after)[0][::25]:
        c = locate(route, path.x[i], path.y[i], path.heading[i], v, hint_s=path.s_route[i])
        assert c.offset == pytest.approx(m.d_to, abs=2e-3)      # polyline projection
        assert c.heading_error == pytest.approx(0.0, abs=1e-3)
    q = route.sample(path.s_route[after])
    want = q["curvature"] / (1.0 - m.d_to * q["curvature"])
    got = menger_curvature(path.x, path.y)[after]
    inner = slice(1, -1)
    np.testing.assert_allclose(got[inner], want[inner], atol=2e-5)
    # before the manoeuvre: the present lane, from behind_m behind the car
    assert path.s_route[0] == pytest.approx(car.s - CFG.behind_m, abs=1e-9)
    before = path.s_route <= m.s_start
    np.testing.assert_allclose(path.offset[before], m.d_from, atol=1e-12)
    assert m.s_start == pytest.approx(car.s + max(CFG.min_lead_m, CFG.lead_time_s * v))
    assert path.s_at(m.s_start) == pytest.approx(change.s_start_path)
    assert path.s_route[-1] == pytest.approx(route.length)


PRESETS = ["cautious", "aggressive"]
SPEEDS = [4.0, 8.0, 13.9, 20.0]


@pytest.mark.parametrize("name", PRESETS)
@pytest.mark.parametrize("v", SPEEDS)
@pytest.mark.parametrize("which", ["straight", "left_curve", "right_curve"])
def test_lateral_acceleration_and_jerk_inside_the_opm_at_the_cars_speed(which, v, name,
                                                                         request):
    route = request.getfixturevalue(which)
    opm = preset(name)
    # in the curves: the car at the clothoid's entry, so the manoeuvre spans it
    s_car = 300.0 if which == "straight" else 90.0
    a_budget = (1 - CFG.margin) * opm.a_y_max
    j_budget = (1 - CFG.margin) * opm.j_y_max
    for direction, lane in (("left", 0), ("right", 1)):
        lanes = LaneState.initial(CFG, lane=lane)
        car = car_at(route, s_car, v, lanes.d0)
        if v * v * np.abs(route.curvature).max() > a_budget:
            # the curve alone, at this speed, is beyond what the manoeuvre may use
            exc = refused(route, lanes, car, direction, opm)
            assert exc.reason == "opm" and "a_y" in str(exc), str(exc)
            continue
        change = plan_lane_change(route, lanes, car, direction, opm, CFG)
        a_y, j_y, _, _ = measured(route, change, v)
        assert a_y.max() <= a_budget * 1.01, (a_y.max(), a_budget)
        assert j_y.max() <= j_budget * 1.01, (j_y.max(), j_budget)
        # the design's own figures agree with the measurement
        assert change.peak_a_y == pytest.approx(a_y.max(), rel=0.01, abs=1e-3)
        assert change.peak_j_y == pytest.approx(j_y.max(), rel=0.02, abs=1e-3)
        # on the straight it is the shortest the jerk (or a_y) allows, within the rounding
        if which == "straight":
            width = CFG.lane_width
            need = max(CFG.min_length, v * math.sqrt(C_A * width / a_budget),
                       v * (C_J * width / j_budget) ** (1 / 3))
            assert need <= change.manoeuvre.length <= math.ceil(need) + 1e-9


def test_the_road_curvature_counts(straight, left_curve):
    """In the curve the lane change to the inside (left) needs more than on a straight: the
    road's v^2 kappa is part of |a_y|; at a speed where the curve alone nearly fills the
    budget it is refused."""
    opm = preset("cautious")
    v = 14.0
    lanes = LaneState.initial(CFG)
    on_straight = plan_lane_change(straight, lanes, car_at(straight, 90.0, v), "left", opm,
                                   CFG)
    into_curve = plan_lane_change(left_curve, lanes, car_at(left_curve, 90.0, v), "left", opm,
                                  CFG)
    assert into_curve.manoeuvre.length > on_straight.manoeuvre.length + 5.0
    a_y, _, _, _ = measured(left_curve, into_curve, v)
    assert a_y.max() > v * v / 400.0                   # the curve's own part is in it
    assert a_y.max() <= (1 - CFG.margin) * opm.a_y_max * 1.01
    with pytest.raises(LaneChangeRefused) as exc:
        plan_lane_change(left_curve, lanes, car_at(left_curve, 200.0, 17.5), "left", opm, CFG)
    assert exc.value.reason == "opm"
    assert "a_y" in str(exc.value)


def test_the_planner_keeps_the_path_and_can_hold_the_speed_on_it(straight):
    """What the planner does with the published path: it smooths it again (within 1 cm here)
    and plans on it; from the car's speed and no acceleration the plan can hold that speed
    through the manoeuvre inside the OPM."""
    from opm_control.planning.velocity import PlannerConfig, VelocityPlanner
    v = 10.0
    opm = preset("cautious")
    change = plan_lane_change(straight, LaneState.initial(CFG), car_at(straight, 300.0, v),
                              "left", opm, CFG)
    again = Route.from_polyline(change.path.x, change.path.y)
    assert again.deviation_from(change.path.x, change.path.y) < 0.01
    s_car = change.path.s_at(300.0)
    prof = VelocityPlanner(PlannerConfig(v_max=v)).plan(again, opm, v0=v, a0=0.0, s0=s_car,
                                                       end="stop")
    assert max(prof.violations().values()) <= 0.5
    m0, m1 = change.s_start_path, change.s_end_path
    during = (prof.s >= m0) & (prof.s <= m1)
    assert prof.v[during].min() >= v - 0.05          # no slowing down for the manoeuvre
    assert np.abs(prof.a_y[during]).max() <= (1 - CFG.margin) * opm.a_y_max * 1.02


def test_a_second_change_back_and_cpu_time(straight):
    opm = preset("aggressive")
    lanes = LaneState.initial(CFG)
    first = plan_lane_change(straight, lanes, car_at(straight, 100.0, 12.0), "left", opm, CFG)
    lanes = first.lanes
    assert lanes.lane == 1
    for past_end, folded in ((1.0, False), (20.0, True)):
        s_after = first.manoeuvre.s_end + past_end
        back = plan_lane_change(straight, lanes, car_at(straight, s_after, 12.0,
                                                        CFG.lane_width), "right", opm, CFG)
        assert back.lanes.lane == 0
        # the new path begins behind the car on the reference it had (1 m past the end:
        # the first change's tail), and comes back to lane 0
        s0 = back.path.s_route[:20]
        np.testing.assert_allclose(back.path.offset[:20], first.lanes.offset(s0), atol=1e-12)
        assert back.path.offset[-1] == pytest.approx(0.0, abs=1e-12)
        assert (len(back.lanes.manoeuvres) == 1) is folded
        assert back.lanes.d0 == pytest.approx(CFG.lane_width if folded else 0.0)
    # CPU time of one generation (this thread): a few ms
    times = []
    for _ in range(5):
        t0 = time.thread_time()
        plan_lane_change(straight, LaneState.initial(CFG), car_at(straight, 100.0, 12.0),
                         "left", opm, CFG)
        times.append(time.thread_time() - t0)
    print(f"lane change generation: CPU {1e3 * min(times):.1f}-{1e3 * max(times):.1f} ms")
    assert min(times) < 0.05


# -- refusals -----------------------------------------------------------------------------------
def refused(route, lanes, car, direction, opm, cfg=CFG) -> LaneChangeRefused:
    with pytest.raises(LaneChangeRefused) as exc:
        plan_lane_change(route, lanes, car, direction, opm, cfg)
    assert exc.value.reason in REASONS
    assert str(exc.value)
    return exc.value


def test_every_refusal_reason_fires(straight, tight):
    opm = preset("cautious")
    lane0 = LaneState.initial(CFG)
    ok_car = car_at(straight, 300.0, 10.0)
    seen = {}

    def check(reason, words, *args, **kw):
        exc = refused(*args, **kw)
        assert exc.reason == reason, (reason, str(exc))
        for w in words:
            assert w in str(exc), (w, str(exc))
        seen[reason] = str(exc)

    check("direction", ["left"], straight, lane0, ok_car, "up", opm)
    check("no_lane", ["no lane to the right"], straight, lane0, ok_car, "right", opm)
    check("no_lane", ["no lane to the left", "lane 1 of 2"], straight,
          LaneState.initial(CFG, lane=1), car_at(straight, 300.0, 10.0, CFG.lane_width),
          "left", opm)
    check("no_opm", ["OPM"], straight, lane0, ok_car, "left", None)
    check("no_pose", ["pose"], straight, lane0, None, "left", opm)
    check("stale_pose", ["0.80 s old"], straight, lane0, replace(ok_car, age_s=0.8), "left",
          opm)
    check("too_slow", ["standing still"], straight, lane0, replace(ok_car, speed=0.0),
          "left", opm)
    check("too_slow", ["too slow (2.00 m/s)"], straight, lane0, replace(ok_car, speed=2.0),
          "left", opm)
    check("off_lane", ["+1.00 m"], straight, lane0, car_at(straight, 300.0, 10.0, 1.0),
          "left", opm)
    check("off_lane", ["deg"], straight, lane0,
          car_at(straight, 300.0, 10.0, heading_error=0.3), "left", opm)
    # in progress: right after an accepted change, before its end
    change = plan_lane_change(straight, lane0, ok_car, "left", opm, CFG)
    mid = 0.5 * (change.manoeuvre.s_start + change.manoeuvre.s_end)
    check("in_progress", ["in progress"], straight, change.lanes,
          car_at(straight, mid, 10.0, float(change.lanes.offset(np.array([mid]))[0])),
          "right", opm)
    # ... or one that is accepted but not yet begun
    check("in_progress", ["in progress"], straight, change.lanes, ok_car, "right", opm)
    # not enough route left: the manoeuvre (73 m at 10 m/s cautious) plus stopping
    near_end = car_at(straight, straight.length - 120.0, 10.0)
    check("route_end", ["not enough route left", "stopping"], straight, lane0, near_end,
          "left", opm)
    # in a tight curve the road alone is beyond the OPM at this speed
    check("opm", ["a_y", "OPM"], tight, lane0, car_at(tight, 95.0, 8.0), "left", opm)
    # too long for max_length
    check("opm", ["max_length"], straight, lane0, replace(ok_car, speed=30.0), "left", opm,
          cfg=replace(CFG, max_length=100.0))
    assert set(seen) == set(REASONS) - {"geometry"}
    for reason, text in sorted(seen.items()):
        print(f"{reason}: {text}")


def test_route_end_when_only_a_longer_manoeuvre_would_do(left_curve):
    """In the curve the straight-road length is not enough; the longer one that is would
    not leave room to stop: refused as route_end, not opm."""
    opm = preset("cautious")
    v = 13.0
    lanes = LaneState.initial(CFG)
    car = car_at(left_curve, 90.0, v)
    full = plan_lane_change(left_curve, lanes, car, "left", opm, CFG)
    assert full.candidates > 1            # longer than the straight-road length
    need_end = full.manoeuvre.s_end
    # cut the route so that only a little less than the manoeuvre fits before the stop
    stop = stopping_distance(v, opm) + CFG.stop_margin_m
    cut_at = need_end + stop - 3.0
    p = routes.sample(routes.integrate(routes.straight(100.0) + routes.turn(90.0, 400.0, 60.0)
                                       + routes.straight(600.0)), 1.0)
    keep = p["s"] <= cut_at
    short = Route.from_samples(p["x"][keep], p["y"][keep])
    exc = refused(short, lanes, car_at(short, 90.0, v), "left", opm)
    assert exc.reason == "route_end", str(exc)


def test_geometry_lane_too_tight():
    """A lane 7 m to the inside of an R 8 m hairpin does not exist."""
    route = make_route(routes.straight(200.0) + routes.turn(180.0, 8.0, 4.0)
                       + routes.straight(200.0))
    cfg = replace(CFG, lanes=3, lane_width=3.5)
    lanes = LaneState.initial(cfg, lane=1)
    exc = refused(route, lanes, car_at(route, 30.0, 5.0, cfg.lane_width), "left",
                  preset("extremely_aggressive"), cfg)
    assert exc.reason == "geometry", str(exc)


def test_config_is_validated():
    with pytest.raises(PlanningError, match="route_lane"):
        LaneChangeConfig(lanes=2, route_lane=2)
    with pytest.raises(PlanningError, match="lane_width"):
        LaneChangeConfig(lane_width=0.0)
    with pytest.raises(PlanningError, match="margin"):
        LaneChangeConfig(margin=1.0)
    with pytest.raises(PlanningError, match="max_length"):
        LaneChangeConfig(min_length=50.0, max_length=40.0)
    assert LaneChangeConfig(lanes=3, route_lane=1).offset_of(0) == -3.5


def test_locate_and_peaks_helpers(straight):
    c = car_at(straight, 250.0, 9.0, offset=-0.4, heading_error=0.05)
    assert c.s == pytest.approx(250.0, abs=1e-6)
    assert c.offset == pytest.approx(-0.4, abs=1e-9)
    assert c.heading_error == pytest.approx(0.05, abs=1e-9)
    m = Manoeuvre(100.0, 80.0, 0.0, 3.5)
    lanes = LaneState(1, 0.0, (m,))
    a, _, j, _ = lateral_peaks(straight, lanes, 90.0, 190.0, 10.0)
    # (the curvature of the path is d'' / (1 + d'^2)^1.5 and sigma grows faster than s:
    # a little less than the small-slope figures, which are therefore conservative)
    assert a == pytest.approx(C_A * 3.5 * 100 / 80 ** 2, rel=5e-3)
    assert a < C_A * 3.5 * 100 / 80 ** 2
    assert j == pytest.approx(C_J * 3.5 * 1000 / 80 ** 3, rel=0.025)
    assert j < C_J * 3.5 * 1000 / 80 ** 3
