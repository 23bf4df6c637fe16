"""The velocity planner: limits checked independently on several paths and OPMs, replanning
continuity and the started-outside flag, windowed solving, bad input and failed solves.

Every limit is re-measured from the output s, x, y, v, t with a forward-difference stencil
written here (curvature from the change of chord heading), besides check.py."""
import threading

import numpy as np
import pytest

from opm_control.opm import OPM, preset
from opm_control.planning import routes
from opm_control.planning.errors import PlanningError
from opm_control.planning.route import Route
from opm_control.planning.velocity import COLUMNS, PlannerConfig, Profile, VelocityPlanner
from opm_control.paths import config_path

TOL = 0.5  # percent, as in the issue


def forward_measure(p: Profile, opm: OPM, start: int = 0) -> dict[str, float]:
    """Worst excess (percent) over each limit from s, x, y, v, t only, forward differences."""
    s, x, y, v, t = (np.asarray(c)[start:] for c in (p.s, p.x, p.y, p.v, p.t))
    ds, dt = np.diff(s), np.diff(t)
    assert np.all(dt > 0)
    ax = np.diff(v) / dt
    hd = np.unwrap(np.arctan2(np.diff(y), np.diff(x)))
    k = np.zeros(len(s))
    k[1:-1] = np.diff(hd) / (0.5 * (ds[:-1] + ds[1:]))
    k[0], k[-1] = k[1], k[-2]
    ay = v * v * k
    jx = np.diff(ax) / (0.5 * (dt[:-1] + dt[1:]))
    jy = np.diff(ay) / dt
    pct = lambda val, lim: float(100 * (np.max(val) / lim - 1))  # noqa: E731
    out = {"a_x_max": pct(ax, opm.a_x_max), "a_x_min": pct(-ax, -opm.a_x_min),
           "a_y_max": pct(np.abs(ay), opm.a_y_max), "j_x_max": pct(np.abs(jx), opm.j_x_max),
           "j_y_max": pct(np.abs(jy), opm.j_y_max)}
    if p.speed_limit is not None:
        out["speed"] = float(100 * np.max(v / np.asarray(p.speed_limit)[start:] - 1))
    return out


def assert_within(p: Profile, opm: OPM, tol=TOL, start=0):
    fwd = forward_measure(p, opm, start)
    bad = {k: round(v, 3) for k, v in fwd.items() if v > tol}
    assert not bad, f"limits exceeded (forward differences): {bad}"
    chk = p.violations(opm)
    bad = {k: round(v, 3) for k, v in chk.items() if k != "t_consistency" and v > tol}
    assert not bad, f"limits exceeded (check.py): {bad}"


@pytest.fixture(scope="module")
def planner():
    return VelocityPlanner(PlannerConfig())


@pytest.fixture(scope="module")
def urban():
    return Route.from_csv(config_path("routes/urban_block.csv"), closed=True)


@pytest.fixture(scope="module")
def s_curve():
    """400 m: straight, left R 40, right R 25, a 30 km/h stretch, straight."""
    kmh = 1 / 3.6
    pieces = (routes.straight(80, 50 * kmh) + routes.turn(70, 40, 15, 50 * kmh)
              + routes.straight(30, 50 * kmh) + routes.turn(-80, 25, 12, 50 * kmh)
              + routes.straight(60, 30 * kmh) + routes.straight(120, 50 * kmh))
    g = routes.sample(routes.integrate(pieces), 2.0)
    return Route.from_polyline(g["x"], g["y"], g["speed_limit"])


@pytest.fixture(scope="module")
def kinked():
    """An OSM-like polyline with sharp corners (open)."""
    X = np.array([0, 150, 150, 260, 330], float)
    Y = np.array([0, 0, 120, 120, 40], float)
    return Route.from_polyline(X, Y)


CUSTOM = OPM(1.2, -1.5, 2.0, 0.8, 1.0)


@pytest.mark.parametrize("opm_name", ["cautious", "aggressive", "road_test"])
def test_urban_block_all_limits(planner, urban, opm_name):
    opm = preset(opm_name)
    p = planner.plan(urban, opm)
    assert_within(p, opm)
    assert p.v[0] == 0 and p.v[-1] == 0 and p.a_x[0] == 0
    assert p.length_m == pytest.approx(urban.length, rel=1e-9)
    # the limits are used, not just respected: it reaches the 50 km/h cap and a_y in turns
    assert p.v.max() > 0.99 * 50 / 3.6
    assert np.abs(p.a_y).max() > 0.95 * opm.a_y_max or opm_name == "aggressive"
    assert not p.started_outside and p.inside_from_s == p.s[0]


def test_urban_block_travel_time_is_plausible(planner, urban):
    """Slower than the jerk-free optimum (a lower bound), faster than a crude plan."""
    from opm_control.planning.grid import forward_backward
    opm = preset("cautious")
    p = planner.plan(urban, opm)
    vmax = np.minimum(50 / 3.6, np.sqrt(opm.a_y_max / np.maximum(np.abs(p.curvature), 1e-9)))
    vfb = forward_backward(p.s, vmax, opm.a_x_max, opm.a_x_min, 0.0, 0.0)
    t_fb = np.sum(2 * np.diff(p.s) / (vfb[1:] + vfb[:-1]))
    assert t_fb < p.travel_time_s < 1.08 * t_fb
    # the reference numbers of the issue (157.9 s with all five limits, toppra 151.8 s)
    assert 150.0 < p.travel_time_s < 162.0


@pytest.mark.parametrize("opm", [preset("cautious"), preset("aggressive"), CUSTOM],
                         ids=["cautious", "aggressive", "custom"])
def test_s_curve_with_speed_limit_change(planner, s_curve, opm):
    p = planner.plan(s_curve, opm)
    assert_within(p, opm)
    zone = p.speed_limit < 10
    assert zone.any() and np.all(p.v[zone] <= p.speed_limit[zone] * 1.005)


def test_kinked_polyline_slows_for_the_corners(planner, kinked):
    opm = preset("road_test")
    p = planner.plan(kinked, opm)
    assert_within(p, opm)
    corner = np.argmin(np.hypot(p.x - 150, p.y - 0))
    assert p.v[corner] < 3.0  # a 0.5 m corridor around a 90 deg kink is a tight turn


def test_free_end_and_partial_length(planner, s_curve):
    opm = preset("cautious")
    p = planner.plan(s_curve, opm, end="free")
    assert p.v[-1] > 5.0
    assert_within(p, opm)
    q = planner.plan(s_curve, opm, s0=50.0, length=150.0, v0=5.0, end="free")
    assert q.s[0] == pytest.approx(50.0) and q.length_m == pytest.approx(150.0)


def test_rural_route_windowed(planner):
    r = Route.from_csv(config_path("routes/rural_curvy.csv"))
    opm = preset("road_test")
    p = VelocityPlanner(PlannerConfig(v_max=100 / 3.6)).plan(r, opm)
    assert p.windows > 1
    assert_within(p, opm)


def test_window_hand_over_is_exact_and_near_optimal(s_curve):
    opm = preset("cautious")
    small = VelocityPlanner(PlannerConfig(window=48, sizes=(32, 48), min_overlap=40.0))
    p = small.plan(s_curve, opm)
    assert p.windows >= 3
    assert_within(p, opm)
    full = VelocityPlanner(PlannerConfig()).plan(s_curve, opm)
    assert full.windows == 1
    assert p.travel_time_s == pytest.approx(full.travel_time_s, rel=0.005)


# -- replanning ---------------------------------------------------------------------------------
def _state(p: Profile, s0: float) -> tuple[float, float]:
    st = p.at(s0)
    return st["v"], st["a_x"]


def test_replan_mid_route_starts_exactly_at_the_state(planner, urban):
    old = planner.plan(urban, preset("aggressive"))
    # accelerating out of the first turn, on the straight
    i = int(np.flatnonzero((old.a_x > 0.8) & (np.abs(old.curvature) < 1e-3) & (old.s > 200))[0])
    s0 = float(old.s[i]) + 0.4      # between samples of the old plan
    v0, a0 = _state(old, s0)
    assert v0 > 5 and a0 > 0.5
    new_opm = preset("road_test")
    p = planner.plan(urban, new_opm, v0=v0, a0=a0, s0=s0, end="free", length=500.0)
    assert p.s[0] == pytest.approx(s0)
    assert p.v[0] == v0 and p.a_x[0] == a0
    # no acceleration step: the first step's mean acceleration is reached within the jerk
    # limit, and no jerk spike anywhere
    dt0 = p.t[1] - p.t[0]
    a_first = (p.v[1] - p.v[0]) / dt0
    assert abs(a_first - a0) <= new_opm.j_x_max * dt0 * 0.5 * 1.01 + 1e-9
    m = p.violations(new_opm, include_transition=True)
    assert m["j_x_max"] <= TOL
    assert_within(p, new_opm, start=int(np.searchsorted(p.s, p.inside_from_s)))


def test_slower_style_chosen_in_a_curve(planner, urban):
    """Aggressive speed in the R 15 m turn, then cautious: outside the new OPM at once."""
    old = planner.plan(urban, preset("aggressive"))
    k = np.abs(old.curvature)
    i = int(np.flatnonzero((k > 0.06) & (old.s < 400))[0])   # entering the arc
    s0 = float(old.s[i])
    v0, a0 = _state(old, s0)
    new = preset("cautious")
    assert v0 * v0 * k[i] > new.a_y_max * 1.5
    p = planner.plan(urban, new, v0=v0, a0=a0, s0=s0, end="free", length=300.0)
    assert p.started_outside and "a_y_max" in p.outside_reasons
    assert p.v[0] == v0 and p.a_x[0] == a0
    assert s0 < p.inside_from_s < s0 + 40.0
    # it brakes from the start, jerk-limited (no step, no spike), and then stays inside
    m = p.violations(new, include_transition=True)
    assert m["j_x_max"] <= TOL and m["a_y_max"] > 50     # the transition is outside a_y
    after = int(np.searchsorted(p.s, p.inside_from_s))
    assert_within(p, new, start=after)
    # the acceleration turns down at once (it was positive): never above a0 by more than
    # the transition's a_x slack (0.02, VelocityPlanner._transition), and within 5 m down by
    # at least half of what the jerk limit allows (a strictly falling a_x over the first
    # samples held by chance: from this start state the planner of ae26024 gives 0.294,
    # 0.251, 0.257, ..., a rise at the second step; this one 0.294, 0.297, 0.245, ...)
    assert np.max(p.a_x[:6]) <= a0 + 0.02
    assert p.a_x[5] <= a0 - 0.5 * new.j_x_max * (p.t[5] - p.t[0])


def test_started_inside_is_not_flagged(planner, urban):
    p = planner.plan(urban, preset("cautious"), v0=8.0, a0=0.0, s0=650.0, end="free",
                     length=200.0)
    assert not p.started_outside and p.outside_reasons == ()
    assert_within(p, preset("cautious"))


def test_acceleration_above_the_new_limit(planner, s_curve):
    new = preset("cautious")
    p = planner.plan(s_curve, new, v0=6.0, a0=1.8, s0=10.0, end="free", length=200.0)
    assert p.started_outside and "a_x_max" in p.outside_reasons
    assert p.a_x[0] == 1.8
    m = p.violations(new, include_transition=True)
    assert m["j_x_max"] <= TOL                      # comes down at the jerk limit
    # ... as fast as it allows: 1.8 -> 0.9 at the planned 0.6 (1 - jerk_margin) m/s^3 takes
    # 1.5 s / (1 - jerk_margin)
    ramp = (1.8 - 0.9) / (new.j_x_max * (1.0 - planner.config.jerk_margin))
    t_in = np.interp(p.inside_from_s, p.s, p.t)
    assert t_in < ramp / 0.8 + 0.5
    assert_within(p, new, start=int(np.searchsorted(p.s, p.inside_from_s)))


def test_infeasible_future_fails_or_uses_the_fallback(planner, urban):
    """13.9 m/s 90 m before the R 15 m turn cannot be made at cautious limits."""
    old = planner.plan(urban, preset("aggressive"))
    v0, a0 = _state(old, 100.0)
    with pytest.raises(PlanningError) as err:
        planner.plan(urban, preset("cautious"), v0=v0, a0=a0, s0=100.0, end="free",
                     length=300.0)
    assert err.value.reason == "solver"
    p = planner.plan(urban, preset("cautious"), v0=v0, a0=a0, s0=100.0, end="free",
                     length=300.0, fallback_opm=preset("aggressive"))
    assert p.started_outside and "infeasible_from_state" in p.outside_reasons
    assert p.v[0] == v0
    assert_within(p, preset("cautious"), start=int(np.searchsorted(p.s, p.inside_from_s)))
    assert_within(p, preset("aggressive"))


# -- bad input and failures ---------------------------------------------------------------------
@pytest.mark.parametrize("kwargs, words", [
    ({"v0": float("nan")}, "v0 must be a finite"),
    ({"v0": -1.0}, "v0 must be >= 0"),
    ({"a0": float("inf")}, "a0 must be a finite"),
    ({"s0": 1e6}, "outside the route"),
    ({"s0": 399.5}, "left"),
    ({"end": "park"}, "end must be one of"),
    ({"v0": 13.0, "s0": 380.0}, "cannot stop"),
])
def test_bad_state(planner, s_curve, kwargs, words):
    with pytest.raises(PlanningError, match=words):
        planner.plan(s_curve, preset("cautious"), **kwargs)


def test_bad_opm_and_route(planner, s_curve):
    with pytest.raises(PlanningError, match="OPM does not validate") as e:
        planner.plan(s_curve, OPM(1.0, 0.5, 1.0, 0.5, 0.5))   # a_x_min must be negative
    assert e.value.reason == "opm"
    with pytest.raises(PlanningError, match="OPM does not validate"):
        planner.plan(s_curve, OPM(1.0, -1.0, float("nan"), 0.5, 0.5))
    with pytest.raises(PlanningError, match="must be an OPM"):
        planner.plan(s_curve, (1, -1, 1, 0.5, 0.5))
    with pytest.raises(PlanningError, match="must be a Route"):
        planner.plan([(0, 0), (1, 1)], preset("cautious"))


def test_failed_solve_raises_not_garbage(s_curve):
    bad = VelocityPlanner(PlannerConfig(max_iter=2))
    with pytest.raises(PlanningError) as e:
        bad.plan(s_curve, preset("cautious"))
    assert e.value.reason == "solver" and "failed" in str(e.value)


def test_solve_time_is_bounded_in_cpu_time_not_wall_time(s_curve):
    """A loaded host stretches the wall time of a solve, not its CPU time: the limit that
    fails a window is IPOPT's max_cpu_time, so the same plan succeeds idle and loaded. A
    limit below what the solve needs fails it, by name."""
    c = PlannerConfig()
    assert c.ipopt_options()["max_cpu_time"] == c.max_cpu_time
    assert c.max_wall_time > 10 * c.max_cpu_time                # only a backstop
    starved = VelocityPlanner(PlannerConfig(max_cpu_time=1e-6))
    with pytest.raises(PlanningError, match="CpuTime") as e:
        starved.plan(s_curve, preset("cautious"))
    assert e.value.reason == "solver"
    with pytest.raises(PlanningError, match="max_cpu_time must be a positive number"):
        VelocityPlanner(PlannerConfig(max_cpu_time=0.0))


def test_bad_config():
    with pytest.raises(PlanningError, match="config"):
        VelocityPlanner(PlannerConfig(ds=0.0))
    with pytest.raises(PlanningError, match="config"):
        VelocityPlanner(PlannerConfig(margin=0.5))
    with pytest.raises(PlanningError, match="stop_decel_fraction"):
        VelocityPlanner(PlannerConfig(stop_decel_fraction=0.3))


def test_the_final_stop_keeps_its_reserve_and_nothing_else_does(s_curve):
    """stop_decel_fraction: the stop at the end brakes at most that share of a_x_min (the
    rest is the controller's for a late car); the braking before the 30 km/h stretch keeps
    the whole OPM, and the plan is still within it and at rest at its end."""
    opm, f = preset("aggressive"), 0.85
    full = VelocityPlanner(PlannerConfig()).plan(s_curve, opm)
    kept = VelocityPlanner(PlannerConfig(stop_decel_fraction=f)).plan(s_curve, opm)
    for p in (full, kept):
        assert_within(p, opm)
        assert p.v[-1] == pytest.approx(0.0, abs=1e-6)
    s, a = np.asarray(kept.s), np.asarray(kept.a_x)
    last = s[-1] - s < 60.0                      # the final stop from 50 km/h: ~45 m
    assert np.min(np.asarray(full.a_x)[last]) < f * opm.a_x_min - 0.1   # it did brake harder
    assert np.min(a[last]) >= f * opm.a_x_min * (1 + 1e-3)
    assert np.min(a[~last]) == pytest.approx(np.min(np.asarray(full.a_x)[~last]), abs=0.02)
    assert 0.0 < kept.t[-1] - full.t[-1] < 0.6     # the reserve's cost: a gentler stop


# -- API details --------------------------------------------------------------------------------
def test_profile_csv_and_columns(planner, s_curve, tmp_path):
    p = planner.plan(s_curve, preset("cautious"))
    path = tmp_path / "plan.csv"
    p.to_csv(path)
    lines = path.read_text().splitlines()
    assert lines[0] == ",".join(COLUMNS) == "s,x,y,heading,curvature,v,a_x,a_y,j_x,j_y,t"
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    assert data.shape == (len(p), 11)
    assert np.allclose(data[:, 5], p.v, atol=1e-6)
    assert np.all(np.diff(data[:, 10]) > 0)
    assert p.solve_time_s > 0 and p.status == "Solve_Succeeded"


def test_deterministic_and_thread_safe(planner, s_curve):
    opm = preset("road_test")
    ref = planner.plan(s_curve, opm)
    out = []

    def work():
        out.append(planner.plan(s_curve, opm))

    threads = [threading.Thread(target=work) for _ in range(2)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert len(out) == 2
    for p in out:
        assert np.allclose(p.v, ref.v, atol=1e-6)


def test_prebuilt_nlps_give_the_same_plans_and_build_nothing_later(s_curve):
    """The planner node builds every NLP size at start-up (prebuild_nlps): the plans must be
    bitwise those of a planner that builds each size when first needed, and a plan after
    warm_up() spends no time building. (Both planners make the same first plan: a plan
    warm-starts from the last one of the same route and OPM, so history must be equal.)"""
    cfg = PlannerConfig(sizes=tuple(range(32, 129, 16)), window=128)
    lazy, ahead = VelocityPlanner(cfg), VelocityPlanner(cfg)
    assert ahead.warm_up() > 0 and ahead.unbuilt_sizes() == []
    built = ahead.build_seconds
    assert built > 0
    first = lazy.plan(s_curve, preset("aggressive"))
    assert lazy.build_seconds > 0
    ahead.plan(s_curve, preset("aggressive"))
    i = int(np.searchsorted(first.s, 150.0))

    def plans(p):
        return [p.plan(s_curve, preset("aggressive")),
                p.plan(s_curve, preset("cautious"), v0=float(first.v[i]), a0=float(first.a_x[i]),
                       s0=float(first.s[i]), end="free", fallback_opm=preset("aggressive"))]

    on_demand, prebuilt = plans(lazy), plans(ahead)
    assert ahead.build_seconds == built
    for a, b in zip(on_demand, prebuilt):
        assert a.nodes == b.nodes and a.iterations == b.iterations
        for c in COLUMNS:
            np.testing.assert_array_equal(getattr(a, c), getattr(b, c))
        assert b.build_time_s == 0.0
