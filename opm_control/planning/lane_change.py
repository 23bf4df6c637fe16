"""Lane change path generation (Bae et al. 2019, sec. 3 and Fig. 4; docs/lane_change.md).

When the passenger (or a higher layer) asks for a lane change, first decide whether it is
possible; if so, generate a continuous-curvature path that moves the car one lane over at its
current speed, with a manoeuvre long enough that the lateral acceleration (the road's own
v^2 kappa included) and the lateral jerk stay inside the active OPM with a margin.

The lanes are offsets of the route (positive to the left) in the route's Frenet frame:
lane i lies at ``(i - route_lane) * lane_width``, lane 0 the rightmost. The manoeuvre is a
lateral offset d(s) over route arc length s that goes from one lane's offset to the next as a
degree-7 Bezier curve whose first four control values are the old lane's offset and whose last
four are the new lane's (the septic "smoothstep" 35u^4 - 84u^5 + 70u^6 - 20u^7): d', d'' and
d''' vanish at both ends, so heading, curvature and the curvature's rate (lateral jerk) join
the lanes without a step. The path is P(s) = r(s) + d(s) n(s), r the route, n its left normal.

Pure numpy; no rclpy.

    from opm_control.planning.lane_change import (LaneChangeConfig, LaneState, locate,
                                                  plan_lane_change)
    cfg = LaneChangeConfig(lane_width=3.5, lanes=2, route_lane=0)
    lanes = LaneState.initial(cfg)                      # on the route's lane
    car = locate(route, x, y, yaw, speed, age_s=0.05)
    change = plan_lane_change(route, lanes, car, "left", opm, cfg)   # or LaneChangeRefused
    change.path.x, change.path.y ...; lanes = change.lanes
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..opm import OPM
from .errors import PlanningError
from .route import Route

#: Coefficients of the septic smoothstep p(u) = sum c_k u^k (its Bernstein control values are
#: 0, 0, 0, 0, 1, 1, 1, 1), lowest power first.
_P = np.polynomial.Polynomial([0.0, 0.0, 0.0, 0.0, 35.0, -84.0, 70.0, -20.0])
_DP = [_P.deriv(k) for k in range(4)]
#: max |p''| and max |p'''| on [0, 1]: on a straight road at speed v the peak lateral
#: acceleration is C_A v^2 |w| / L^2 and the peak lateral jerk C_J v^3 |w| / L^3.
C_A = 7.513188403792245
C_J = 52.5

DIRECTIONS = ("left", "right")
#: Reason codes of a refusal (LaneChangeRefused.reason).
REASONS = ("direction", "no_lane", "no_opm", "no_pose", "stale_pose", "in_progress",
           "too_slow", "off_lane", "route_end", "opm", "geometry")
#: A lane whose offset d comes within this share of the road's radius (1 - d kappa below it)
#: is taken as not there (the offset curve would fold).
MIN_SHRINK = 0.2


class LaneChangeRefused(PlanningError):
    """The lane change is not possible now; ``reason`` is one of REASONS, str() says why."""


@dataclass(frozen=True)
class LaneChangeConfig:
    """Lanes, and how a manoeuvre is chosen (lengths m, times s, speeds m/s).

    lane_width: centre-to-centre distance of neighbouring lanes.
    lanes, route_lane: number of lanes, and the lane the route runs in (0 = rightmost).
    min_speed: below this the car is too slow for a lane change (standing still, creeping).
    margin: share of the OPM's |a_y| and |j_y| kept free (the path is designed to
        (1 - margin) of them: controller transients, a small change of speed).
    lead_time_s, min_lead_m: the manoeuvre begins max(min_lead_m, lead_time_s * v) ahead of
        the car, so the planner's new trajectory reaches the controller before it.
    behind_m: the new path begins this far behind the car (the controller projects the car
        inside it, on the same lane as before).
    min_length, max_length: bounds of the manoeuvre's length (route arc length).
    length_step: relative step of the search for the shortest admissible length.
    stop_margin_m: room kept after the manoeuvre's end and the stopping distance.
    spacing: sample spacing of the generated path.
    pose_timeout_s: an older pose is stale.
    max_offset_error, max_heading_error: the car must be this close to its lane's centre
        (m) and heading (rad) for a lane change to start from it.
    """
    lane_width: float = 3.5
    lanes: int = 2
    route_lane: int = 0
    min_speed: float = 3.0
    margin: float = 0.2
    lead_time_s: float = 3.5
    min_lead_m: float = 10.0
    behind_m: float = 10.0
    min_length: float = 20.0
    max_length: float = 300.0
    length_step: float = 0.02
    stop_margin_m: float = 5.0
    spacing: float = 1.0
    pose_timeout_s: float = 0.5
    max_offset_error: float = 0.75
    max_heading_error: float = 0.15

    def __post_init__(self) -> None:
        def bad(name: str, rule: str) -> None:
            raise PlanningError(f"lane change config: {name} {rule}, got "
                                f"{getattr(self, name)!r}", "config")
        for name in ("lane_width", "min_speed", "lead_time_s", "min_lead_m", "behind_m",
                     "min_length", "max_length", "length_step", "stop_margin_m", "spacing",
                     "pose_timeout_s", "max_offset_error", "max_heading_error"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                bad(name, "must be a finite number")
            if v < 0 or (v == 0 and name in ("lane_width", "max_length", "length_step",
                                             "spacing", "pose_timeout_s")):
                bad(name, "must be positive")
        if isinstance(self.lanes, bool) or not isinstance(self.lanes, int) or self.lanes < 1:
            bad("lanes", "must be an integer >= 1")
        if isinstance(self.route_lane, bool) or not isinstance(self.route_lane, int) \
                or not 0 <= self.route_lane < self.lanes:
            bad("route_lane", f"must be a lane index 0..{self.lanes - 1}")
        if not 0.0 <= self.margin < 1.0:
            bad("margin", "must be in [0, 1)")
        if self.max_length < self.min_length:
            bad("max_length", f"must be >= min_length ({self.min_length})")

    def offset_of(self, lane: int) -> float:
        """Lateral offset of a lane's centre from the route, m, positive to the left."""
        return (lane - self.route_lane) * self.lane_width


@dataclass(frozen=True)
class Manoeuvre:
    """One lane change: d goes from d_from to d_to over [s_start, s_start + length] of route
    arc length."""
    s_start: float
    length: float
    d_from: float
    d_to: float

    @property
    def s_end(self) -> float:
        return self.s_start + self.length

    def offset(self, s: np.ndarray, k: int = 0) -> np.ndarray:
        """k-th derivative (k = 0..3) of the lateral offset at route arc lengths s (m, m/m,
        1/m, 1/m^2); constant before and after."""
        u = (np.asarray(s, dtype=float) - self.s_start) / self.length
        inside = (u > 0.0) & (u < 1.0)
        uc = np.clip(u, 0.0, 1.0)
        w = self.d_to - self.d_from
        if k == 0:
            return self.d_from + w * _DP[0](uc)
        return np.where(inside, w * _DP[k](uc) / self.length ** k, 0.0)


@dataclass(frozen=True)
class LaneState:
    """The reference the car follows: the lane it starts in, the lane changes since (in order
    of s); the lane it ends in is ``lane``."""
    lane: int
    d0: float
    manoeuvres: tuple[Manoeuvre, ...] = ()

    @classmethod
    def initial(cls, cfg: LaneChangeConfig, lane: int | None = None) -> "LaneState":
        lane = cfg.route_lane if lane is None else lane
        return cls(lane, cfg.offset_of(lane))

    def offset(self, s: np.ndarray, k: int = 0) -> np.ndarray:
        """k-th derivative of the reference's lateral offset from the route at s."""
        s = np.asarray(s, dtype=float)
        out = np.full(s.shape, self.d0 if k == 0 else 0.0)
        for m in self.manoeuvres:
            after = s >= m.s_start
            out = np.where(after, m.offset(s, k), out)
        return out

    def in_progress(self, s: float) -> Manoeuvre | None:
        """The lane change the car at route arc length s has not finished (or not begun)."""
        if self.manoeuvres and s < self.manoeuvres[-1].s_end:
            return self.manoeuvres[-1]
        return None

    def then(self, m: Manoeuvre, lane: int, keep_from: float) -> "LaneState":
        """This reference followed by m into lane; lane changes that ended before keep_from
        are folded into d0."""
        kept = tuple(x for x in self.manoeuvres if x.s_end > keep_from)
        d0 = self.d0 if len(kept) == len(self.manoeuvres) else \
            [x for x in self.manoeuvres if x.s_end <= keep_from][-1].d_to
        return LaneState(lane, d0, kept + (m,))


@dataclass(frozen=True)
class CarState:
    """The car relative to the route: arc length of its nearest point (m), lateral offset
    (m, + left), heading minus the route's (rad), speed (m/s), age of the pose (s)."""
    s: float
    offset: float
    heading_error: float
    speed: float
    age_s: float = 0.0


def locate(route: Route, x: float, y: float, yaw: float, speed: float, age_s: float = 0.0,
           hint_s: float | None = None, window: float = 60.0) -> CarState:
    """The car at (x, y, yaw) with ``speed`` on the route: its nearest point (within
    ``window`` m of ``hint_s`` if given), signed offset and heading error."""
    s_all, xs, ys = route.s, route.x, route.y
    lo, hi = 0, len(s_all)
    if hint_s is not None and math.isfinite(hint_s):
        lo = max(int(np.searchsorted(s_all, hint_s - window)) - 1, 0)
        hi = min(int(np.searchsorted(s_all, hint_s + window)) + 1, len(s_all))
    sx, sy = xs[lo:hi], ys[lo:hi]
    dx, dy = np.diff(sx), np.diff(sy)
    seg2 = np.maximum(dx * dx + dy * dy, 1e-18)
    u = np.clip(((x - sx[:-1]) * dx + (y - sy[:-1]) * dy) / seg2, 0.0, 1.0)
    qx, qy = sx[:-1] + u * dx, sy[:-1] + u * dy
    i = int(np.argmin(np.hypot(x - qx, y - qy)))
    s = float(s_all[lo + i] + u[i] * (s_all[lo + i + 1] - s_all[lo + i]))
    fr = _frame(route, np.array([s, s]))
    tx, ty = fr["tx"][0], fr["ty"][0]
    px, py = float(fr["x"][0]), float(fr["y"][0])
    offset = float(-(x - px) * ty + (y - py) * tx)
    heading_error = math.remainder(yaw - math.atan2(ty, tx), 2.0 * math.pi)
    return CarState(s, offset, heading_error, float(speed), float(age_s))


# -- geometry ---------------------------------------------------------------------------------
def _frame(route: Route, s: np.ndarray) -> dict[str, np.ndarray]:
    """The route at arc lengths s from its arc-length splines (quintic): point, unit tangent,
    the parameter speed g = |r'| (1 up to the resampling) and its first two derivatives,
    curvature and its first two derivatives (all with respect to s)."""
    s = np.clip(np.asarray(s, dtype=float), 0.0, route.length)
    xs, ys = route._xs, route._ys
    x, y = xs(s), ys(s)
    x1, y1, x2, y2 = xs(s, 1), ys(s, 1), xs(s, 2), ys(s, 2)
    x3, y3, x4, y4 = xs(s, 3), ys(s, 3), xs(s, 4), ys(s, 4)
    g = np.hypot(x1, y1)
    dot = x1 * x2 + y1 * y2
    g1 = dot / g
    g2 = (x2 * x2 + y2 * y2 + x1 * x3 + y1 * y3) / g - dot * dot / g ** 3
    c = x1 * y2 - y1 * x2
    c1 = x1 * y3 - y1 * x3
    c2 = x2 * y3 - y2 * x3 + x1 * y4 - y1 * x4
    kappa = c / g ** 3
    dkappa = c1 / g ** 3 - 3.0 * c * g1 / g ** 4
    ddkappa = (c2 / g ** 3 - 6.0 * c1 * g1 / g ** 4 - 3.0 * c * g2 / g ** 4
               + 12.0 * c * g1 * g1 / g ** 5)
    return {"s": s, "x": x, "y": y, "tx": x1 / g, "ty": y1 / g, "g": g, "g1": g1, "g2": g2,
            "kappa": kappa, "dkappa": dkappa, "ddkappa": ddkappa}


def _offset_curve(fr: dict[str, np.ndarray], d: np.ndarray, d1: np.ndarray,
                  d2: np.ndarray, d3: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The curve P = r(s) + d(s) n(s): points, heading, curvature, |dP/ds|, and (with d3, the
    third derivative of d) the curvature's derivative along P (d kappa_P / d sigma).

    Frenet formulas: with t, n the route's unit tangent and left normal, t' = g kappa n,
    n' = -g kappa t, A = g (1 - d kappa) and B = d': P' = A t + B n,
    P'' = (A' - B g kappa) t + (A g kappa + d'') n, so kappa_P = N / S^3 with
    N = A (A g kappa + d'') - B (A' - B g kappa), S = |P'| = sqrt(A^2 + B^2)."""
    g, k = fr["g"], fr["kappa"]
    tx, ty = fr["tx"], fr["ty"]
    nx, ny = -ty, tx
    gk = g * k
    a = g * (1.0 - d * k)
    b = d1
    a1 = fr["g1"] * (1.0 - d * k) - g * (d1 * k + d * fr["dkappa"])
    num = a * (a * gk + d2) - b * (a1 - b * gk)
    speed = np.hypot(a, b)
    out = {"x": fr["x"] + d * nx, "y": fr["y"] + d * ny,
           "heading": np.unwrap(np.arctan2(a * ty + b * ny, a * tx + b * nx)),
           "curvature": num / speed ** 3, "ds_dsigma": 1.0 / speed}
    if d3 is not None:
        gk1 = fr["g1"] * k + g * fr["dkappa"]
        a2 = (fr["g2"] * (1.0 - d * k) - 2.0 * fr["g1"] * (d1 * k + d * fr["dkappa"])
              - g * (d2 * k + 2.0 * d1 * fr["dkappa"] + d * fr["ddkappa"]))
        num1 = (2.0 * a * a1 * gk + a * a * gk1 + a1 * d2 + a * d3 - d2 * a1 - b * a2
                + 2.0 * b * d2 * gk + b * b * gk1)
        speed1 = (a * a1 + b * d2) / speed
        dk_ds = num1 / speed ** 3 - 3.0 * num * speed1 / speed ** 4
        out["dcurvature"] = dk_ds / speed
    return out


@dataclass(frozen=True)
class LanePath:
    """A reference path: samples at route arc lengths ``s_route``; ``s`` is the path's own arc
    length from its first sample; ``offset`` the lateral offset from the route."""
    s_route: np.ndarray
    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    offset: np.ndarray

    def s_at(self, s_route: float) -> float:
        """Path arc length at a route arc length."""
        return float(np.interp(s_route, self.s_route, self.s))


def lane_path(route: Route, lanes: LaneState, s_from: float = 0.0,
              spacing: float = 1.0) -> LanePath:
    """The reference ``lanes`` describes, from route arc length s_from to the route's end,
    every ``spacing`` m of route arc length (the last sample at the end)."""
    s_from = float(min(max(s_from, 0.0), route.length))
    n = max(int(math.ceil((route.length - s_from) / spacing - 1e-9)), 1)
    s = np.minimum(s_from + spacing * np.arange(n + 1), route.length)
    if len(s) > 2 and s[-1] - s[-2] < 0.25 * spacing:   # no sliver of a last step
        s = np.delete(s, -2)
    fr = _frame(route, s)
    c = _offset_curve(fr, lanes.offset(s), lanes.offset(s, 1), lanes.offset(s, 2))
    sig = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(c["x"]), np.diff(c["y"])))])
    return LanePath(s, sig, c["x"], c["y"], c["heading"], c["curvature"], lanes.offset(s))


def lateral_peaks(route: Route, lanes: LaneState, s0: float, s1: float, speed: float,
                  step: float = 0.25) -> tuple[float, float, float, float]:
    """(max |a_y|, its route s, max |j_y|, its route s) along the reference between route arc
    lengths s0 and s1 driven at constant ``speed``: a_y = v^2 kappa, j_y = v^3 dkappa/dsigma
    (sigma the path's arc length; both from the Frenet formulas), on a grid of ``step`` m."""
    n = max(int(math.ceil((s1 - s0) / step)), 2)
    s = np.linspace(s0, s1, n + 1)
    fr = _frame(route, s)
    return _peaks(fr, lanes.offset(s), lanes.offset(s, 1), lanes.offset(s, 2),
                  lanes.offset(s, 3), speed)


def _peaks(fr, d, d1, d2, d3, v):
    c = _offset_curve(fr, d, d1, d2, d3)
    a_y = v * v * c["curvature"]
    j_y = v ** 3 * c["dcurvature"]
    ia, ij = int(np.argmax(np.abs(a_y))), int(np.argmax(np.abs(j_y)))
    return (float(abs(a_y[ia])), float(fr["s"][ia]), float(abs(j_y[ij])),
            float(fr["s"][ij]))


def stopping_distance(v: float, opm: OPM) -> float:
    """Distance (m) to stop from v under a_x_min with the jerk limited to j_x_max at the start
    and the end of the braking (a trapezoid of deceleration: v T / 2, T = v/|a| + |a|/j)."""
    a = abs(opm.a_x_min)
    return v * v / (2.0 * a) + v * a / (2.0 * opm.j_x_max)


# -- the decision and the manoeuvre -------------------------------------------------------------
@dataclass(frozen=True)
class LaneChange:
    """An accepted lane change. ``lanes``: the reference from now on; ``path``: it from
    ``behind_m`` behind the car to the route's end (the new /planning/reference_path);
    ``manoeuvre`` in route arc length, ``s_start_path``/``s_end_path`` on the new path;
    the peaks of |a_y| and |j_y| along the manoeuvre at ``speed``; ``cpu_s`` the CPU time
    of the generation (this thread)."""
    direction: str
    lane_from: int
    lane_to: int
    lanes: LaneState
    path: LanePath
    manoeuvre: Manoeuvre
    s_start_path: float
    s_end_path: float
    speed: float
    peak_a_y: float
    peak_j_y: float
    a_y_budget: float
    j_y_budget: float
    candidates: int
    cpu_s: float = 0.0
    info: dict = field(default_factory=dict)

    def describe(self) -> str:
        m = self.manoeuvre
        return (f"lane change {self.direction} to lane {self.lane_to}: {m.length:.1f} m from "
                f"s={m.s_start:.1f} m to s={m.s_end:.1f} m of the route (s={self.s_start_path:.1f}"
                f"-{self.s_end_path:.1f} m of the new path) at {self.speed:.2f} m/s; peak "
                f"|a_y| {self.peak_a_y:.2f} m/s^2, |j_y| {self.peak_j_y:.2f} m/s^3 "
                f"(designed to {self.a_y_budget:.2f}, {self.j_y_budget:.2f})")


def _refuse(reason: str, message: str) -> LaneChangeRefused:
    return LaneChangeRefused(message, reason)


def _lengths(l_lo: float, l_hi: float, rel_step: float) -> list[float]:
    """Candidate lengths from l_lo to l_hi (whole metres), growing by rel_step, >= 1 m."""
    out = [float(l_lo)]
    while out[-1] + 1.0 <= l_hi:
        out.append(float(max(math.ceil(out[-1] * (1.0 + rel_step)), out[-1] + 1.0)))
    return [c for c in out if c <= l_hi] or [float(l_lo)]


def _search(route: Route, lengths: list[float], s_start: float, d_from: float, d_to: float,
            v: float, a_budget: float, j_budget: float, h: float = 0.1):
    """The first of ``lengths`` whose manoeuvre keeps |a_y| <= a_budget and |j_y| <=
    j_budget at speed v: ((manoeuvre, peak a_y, peak j_y) or None, the best tried as
    (score, length, a_y, its s, j_y, its s) or None, s where a lane was too tight or None,
    the number tried)."""
    grid = s_start + h * np.arange(int(math.ceil(lengths[-1] / h)) + 1)
    fr_all = _frame(route, grid)
    best = geom_bad = None
    for count, length in enumerate(lengths, start=1):
        m = Manoeuvre(s_start, length, d_from, d_to)
        k = min(int(math.ceil(length / h)) + 1, len(grid))
        fr = {key: val[:k] for key, val in fr_all.items()}
        d = m.offset(fr["s"])
        shrink = 1.0 - d * fr["kappa"]
        if shrink.min() < MIN_SHRINK:
            geom_bad = float(fr["s"][int(np.argmin(shrink))])
            continue
        a_pk, a_at, j_pk, j_at = _peaks(fr, d, m.offset(fr["s"], 1), m.offset(fr["s"], 2),
                                        m.offset(fr["s"], 3), v)
        score = max(a_pk / a_budget, j_pk / j_budget)
        if best is None or score < best[0]:
            best = (score, length, a_pk, a_at, j_pk, j_at)
        if a_pk <= a_budget and j_pk <= j_budget:
            return (m, a_pk, j_pk), best, geom_bad, count
    return None, best, geom_bad, len(lengths)


def plan_lane_change(route: Route, lanes: LaneState, car: CarState | None, direction: str,
                     opm: OPM | None, cfg: LaneChangeConfig) -> LaneChange:
    """Decide whether the car can change one lane to ``direction`` ('left' or 'right') now and,
    if so, generate the path. Raises LaneChangeRefused (reason in REASONS) otherwise.

    Order of the checks: direction, a lane on that side, OPM, pose (missing, stale), a lane
    change in progress (the car before the end of the last one), speed, the car on its
    lane, room on the route (manoeuvre, stopping distance, stop_margin_m), the OPM along the
    shortest admissible manoeuvre."""
    t_cpu = time.thread_time()
    if direction not in DIRECTIONS:
        raise _refuse("direction", f"direction must be 'left' or 'right', got {direction!r}")
    if route.closed:
        raise PlanningError("lane change: closed routes are not supported", "route")
    step = 1 if direction == "left" else -1
    target = lanes.lane + step
    if not 0 <= target < cfg.lanes:
        raise _refuse("no_lane", f"no lane to the {direction}: the car is in lane "
                                 f"{lanes.lane} of {cfg.lanes} (0 = rightmost)")
    if opm is None:
        raise _refuse("no_opm", "no active OPM yet")
    if car is None:
        raise _refuse("no_pose", "no pose of the car yet")
    if not car.age_s <= cfg.pose_timeout_s:
        raise _refuse("stale_pose", f"the pose is {car.age_s:.2f} s old (more than "
                                    f"{cfg.pose_timeout_s:g} s)")
    busy = lanes.in_progress(car.s)
    if busy is not None:
        raise _refuse("in_progress", f"a lane change is in progress (s={busy.s_start:.1f}-"
                                     f"{busy.s_end:.1f} m, the car at s={car.s:.1f} m)")
    v = car.speed
    if not v >= cfg.min_speed:
        what = "standing still" if abs(v) < 0.1 else f"too slow ({v:.2f} m/s)"
        raise _refuse("too_slow", f"the car is {what}: a lane change needs at least "
                                  f"{cfg.min_speed:g} m/s")
    d_here = float(lanes.offset(np.array([car.s]))[0])
    if abs(car.offset - d_here) > cfg.max_offset_error \
            or abs(car.heading_error) > cfg.max_heading_error:
        raise _refuse("off_lane", f"the car is not settled in its lane: "
                                  f"{car.offset - d_here:+.2f} m "
                                  f"and {math.degrees(car.heading_error):+.1f} deg off its "
                                  f"centre line (at most {cfg.max_offset_error:g} m, "
                                  f"{math.degrees(cfg.max_heading_error):.1f} deg)")
    d_from = cfg.offset_of(lanes.lane)
    d_to = cfg.offset_of(target)
    width = d_to - d_from
    s_start = car.s + max(cfg.min_lead_m, cfg.lead_time_s * v)
    stop = stopping_distance(v, opm)
    room = route.length - stop - cfg.stop_margin_m - s_start
    a_budget = (1.0 - cfg.margin) * opm.a_y_max
    j_budget = (1.0 - cfg.margin) * opm.j_y_max
    # the shortest length that could do on a straight road
    l_straight = max(cfg.min_length, v * math.sqrt(C_A * abs(width) / a_budget),
                     v * (C_J * abs(width) / j_budget) ** (1.0 / 3.0))
    l_straight = math.ceil(l_straight)
    if l_straight > cfg.max_length:
        raise _refuse("opm", f"at {v:.1f} m/s the manoeuvre would need {l_straight:.0f} m, "
                             f"more than max_length {cfg.max_length:g} m")
    if l_straight > room:
        raise _refuse("route_end", f"not enough route left: the manoeuvre needs at least "
                                   f"{l_straight:.0f} m from s={s_start:.0f} m and stopping "
                                   f"{stop:.0f} m (+{cfg.stop_margin_m:g} m), "
                                   f"{route.length - s_start:.0f} m left")
    # search: lengths from l_straight up by length_step (relative, at least 1 m); the first
    # whose a_y and j_y at speed v stay within the budgets (the road's curvature counts)
    l_hi = min(cfg.max_length, room)
    cands = _lengths(l_straight, l_hi, cfg.length_step)
    chosen, best, geom_bad, tried = _search(route, cands, s_start, d_from, d_to, v,
                                            a_budget, j_budget)
    if chosen is None:
        longer = []
        if l_hi < cfg.max_length:   # cut short by the room left: would a longer one do?
            longer = [c for c in _lengths(l_straight, cfg.max_length, cfg.length_step)
                      if l_hi < c <= route.length - s_start]
        if longer and _search(route, longer, s_start, d_from, d_to, v, a_budget,
                              j_budget)[0] is not None:
            raise _refuse("route_end", f"not enough route left: at {v:.1f} m/s a manoeuvre "
                                       f"inside the OPM needs more than the "
                                       f"{room:.0f} m left from s={s_start:.0f} m before "
                                       f"stopping ({stop:.0f} m +{cfg.stop_margin_m:g} m)")
        if best is None:
            raise _refuse("geometry", f"the lane {target} is too tight for its offset "
                                      f"{d_to:+.1f} m near s={geom_bad:.0f} m")
        _, length, a_pk, a_at, j_pk, j_at = best
        raise _refuse("opm", f"no manoeuvre of {cands[0]:.0f}-{cands[-1]:.0f} m at "
                             f"{v:.1f} m/s stays inside the OPM with {cfg.margin:.0%} "
                             f"margin: the best, {length:.0f} m, needs |a_y| {a_pk:.2f} "
                             f"m/s^2 (s={a_at:.0f} m) and |j_y| {j_pk:.2f} m/s^3 "
                             f"(s={j_at:.0f} m); allowed {a_budget:.2f} and {j_budget:.2f} "
                             f"(OPM {opm.a_y_max:g}, {opm.j_y_max:g})")
    m, a_pk, j_pk = chosen
    # the new lane to the route's end must not be tighter than its offset allows
    s_tail = route.s[route.s >= m.s_end]
    if len(s_tail):
        shrink = 1.0 - d_to * route.curvature[route.s >= m.s_end]
        if shrink.min() < MIN_SHRINK:
            raise _refuse("geometry", f"the lane {target} is too tight for its offset "
                                      f"{d_to:+.1f} m near s="
                                      f"{float(s_tail[int(np.argmin(shrink))]):.0f} m")
    new_lanes = lanes.then(m, target, keep_from=car.s - cfg.behind_m)
    path = lane_path(route, new_lanes, car.s - cfg.behind_m, cfg.spacing)
    return LaneChange(direction, lanes.lane, target, new_lanes, path, m, path.s_at(m.s_start),
                      path.s_at(m.s_end), v, a_pk, j_pk, a_budget, j_budget, tried,
                      cpu_s=time.thread_time() - t_cpu,
                      info={"l_straight": float(l_straight), "room_m": float(room),
                            "stopping_m": float(stop)})
