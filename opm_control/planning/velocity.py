"""Minimum-time velocity planning along a route under an OPM (Bae et al. 2019, sec. 3):
casadi + IPOPT, a simultaneous discretised NLP (see nlp.py and docs/planner.md).

    planner = VelocityPlanner(PlannerConfig())          # reusable; caches built NLPs
    profile = planner.plan(route, preset("cautious"))   # rest to rest
    profile = planner.plan(route, opm, v0=8.0, a0=0.4, s0=120.0, end="free")  # replan

No rclpy. One plan() at a time per planner (a lock serialises calls), so a node can run it in
a worker thread.
"""
from __future__ import annotations

import csv
import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..opm import OPM, OPMError
from . import check
from .errors import PlanningError
from .grid import forward_backward, place_nodes, ramp_cap, refine_to
from .nlp import Template, TemplateCache
from .route import Route
from .vehicle_limits import SteeringLimits

COLUMNS = ("s", "x", "y", "heading", "curvature", "v", "a_x", "a_y", "j_x", "j_y", "t")
ENDS = ("stop", "free")
KMH = 1.0 / 3.6
_OK_STATUS = {"Solve_Succeeded", "Solved_To_Acceptable_Level"}
#: sample spacing (m) below which the planner takes the route's interpolated curvature
#: instead of the circle through the neighbouring samples (the graded ends at rest)
GRADED_CURVATURE_STEP = 0.05
#: the body-frame headroom (VelocityPlanner._body_frame_headroom) leaves at least this share
#: of the jerk bounds
BODY_FLOOR = 0.5


@dataclass(frozen=True)
class PlannerConfig:
    """Planner settings (SI units). The defaults are what the benchmark measures.

    ds: output resolution (m); also the finest NLP spacing.
    stop_decel_fraction: a plan that stops at its end brakes there at most this share of the
        OPM's deceleration (over the last stretch the fastest allowed speed needs to stop at
        it; _stop_reserve): the rest is the controller's, to bring a car late on the plan to
        rest at the end inside the OPM. 1: none (the planner's own default); the planner
        node plans with its stop_decel_fraction parameter (config/params.yaml, 0.85).
    rest_refine, rest_length: when the plan starts at rest (or stops), its first (last)
        rest_length m are sampled rest_refine times finer: a jerk-limited start happens
        within the first metre, which 1 m samples cannot show.
    rest_grade, rest_grade_first, rest_grade_ratio: with rest_grade, those samples are also
        graded towards rest over the jerk phase (at rest_grade_first m, growing by
        rest_grade_ratio; _rest_head): the ends come within 1-2.5 % of the analytic
        jerk-limited start and stop (6-11 % slower without). Off by default: the controller's
        departure from the held brake and its final stop are tuned on the ungraded ends, and
        ride a graded plan's jerk up to 0.975 of the limit, past their tests' 0.95.
    v_max: vehicle speed cap (m/s), on top of the route's speed limits; 50 km/h (urban).
    h_max: longest NLP segment (m), used where nothing changes fast (straights).
    a_y_span: longest NLP segment (m) where the lateral acceleration can reach its limit.
    accuracy: relative error allowed when the NLP samples the limits only at its nodes; sets
        where nodes are needed (grid.place_nodes).
    margin: the NLP plans against OPM * (1 - margin), so that the limits hold when measured
        independently from the output at ds.
    jerk_margin: the jerk limits are planned at OPM * (1 - jerk_margin) (at least margin):
        headroom for the car's and the estimator's jerk around a plan that rides its jerk
        limits. Measured in-process on the urban block (control/sim.py): 4 % costs 0.4-0.5 %
        of travel time and lifts the estimator's jerk compliance from 98.8 to 99.5 %
        (cautious) and from 99.0 to 100 % (aggressive); the true one from 99.6 to 99.8 % and
        99.75 to 100 %. In the multi-process loop (bench/closed_loop.py, the stack's input
        and actuation latencies) 4 % left the tight urban turns at 98.6-99.3 % (true jerk,
        aggressive and road_test, turn entries and exits at j_y 0.60-0.89 against 0.6);
        8 % costs another 0.6 % of travel time and gives 99.6-99.65 % (estimated 99.1-99.6):
        the planner node plans with its jerk_margin parameter (config/params.yaml, 0.08).
    window: most NLP segments in one solve; longer plans are solved in windows of this size
        that overlap by the stopping distance, each starting exactly at the state the previous
        one reached there (receding horizon; the time grows linearly with length).
    sizes: the NLP sizes that are built (each once, then reused with new parameters); a plan
        smaller than a size is refined to fill it. Empty: build exactly the size needed.
    ease_samples, ease_jerk: if a plan from a moving state is infeasible (the state sits on
        the edge of a jerk limit and the new grid samples it differently), it is retried with
        the jerk limits eased by ease_jerk (relative) over the first ease_samples samples,
        declared as a transition.
    jerk_zone_accel: share of the a_x limits assumed in the estimate of where the lateral
        jerk can reach its limit (those stretches get one-sample NLP segments).
    max_refinements, refine_trigger: after each solve the output is measured independently;
        where a limit is exceeded by more than refine_trigger (relative) the grid there is
        made one sample fine and the window solved again, at most max_refinements times.
    tol, acceptable_tol, max_iter, linear_solver, mu_strategy: IPOPT options.
    max_cpu_time: IPOPT CPU-time limit per window (s): the same solves succeed on a loaded
        host as on an idle one (a 10 s wall-time limit failed the last window of a real road
        whose whole cold plan takes 0.9 s of CPU, with a dozen busy processes on two cores).
    max_wall_time: IPOPT wall-time limit per window (s), a backstop behind max_cpu_time.
    verify: re-measure the profile independently (check.py) and raise PlanningError if a
        limit is exceeded by more than verify_tolerance_pct.
    steering: the car's steering (planning/vehicle_limits.SteeringLimits): the plan keeps the
        steady-state steering rate within its limit at the planned speed (NLP rows, checked
        independently like the OPM). None: no steering constraint. The node, the CLI and
        the benches pass ``default_steering_limits()`` (or the node's margins).
    steering_zone: share of the steering-rate limit above which the upper bound of the rate
        (from the speed envelope) puts one-sample NLP segments and active rows there.
    curvature_sub: points per output step at which the route's continuous curvature and its
        derivative are evaluated (Route.curvature_fine); the steering-rate rows and the node
        placement take the largest magnitude near each sample, the j_y rows the path's values
        at the nodes and at each segment's point of steepest kappa' (docs/planner.md,
        "Between the samples"). 1: the samples' own values only (the
        planner before; its 1 m plans were 0.5-1.3 % faster than the 4x finer reference on
        the real roads' tight corners, and up to 9.5 % over the steering rate between the
        samples).
    ramp_parts: where a_x must turn at the jerk limit (the speed envelope's a_x kinks), NLP
        segments are at most 1 / ramp_parts of a full a_x swing's length (grid.ramp_cap);
        0: no such bound (the planner before: up to 32 m segments between corners, 0.3-1.3 %
        slower than the reference there).
    """
    ds: float = 1.0
    stop_decel_fraction: float = 1.0
    rest_refine: int = 4
    rest_length: float = 6.0
    rest_grade: bool = False
    rest_grade_first: float = 1e-5
    rest_grade_ratio: float = 1.2
    v_max: float = 50.0 * KMH
    h_max: float = 32.0
    a_y_span: float = 4.0
    accuracy: float = 0.002
    margin: float = 0.002
    jerk_margin: float = 0.04
    window: int = 400
    sizes: tuple[int, ...] = tuple(range(32, 401, 16))
    overlap_factor: float = 1.3
    min_overlap: float = 60.0
    tol: float = 3e-4
    acceptable_tol: float = 1e-3
    max_iter: int = 300
    linear_solver: str = "mumps"
    mu_strategy: str = "adaptive"
    max_cpu_time: float = 10.0
    max_wall_time: float = 120.0
    ease_samples: int = 6
    ease_jerk: float = 0.03
    jerk_zone_accel: float = 0.25
    max_refinements: int = 3
    refine_trigger: float = 0.001
    verify: bool = True
    verify_tolerance_pct: float = 1.0
    steering: SteeringLimits | None = None
    steering_zone: float = 0.85
    curvature_sub: int = 8
    ramp_parts: int = 4

    def validate(self) -> None:
        for name in ("ds", "v_max", "h_max", "accuracy", "overlap_factor", "tol",
                     "acceptable_tol", "max_cpu_time", "max_wall_time"):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise PlanningError(f"config: {name} must be a positive number, got {val!r}",
                                    "config")
        if not 0 <= self.margin < 0.1:
            raise PlanningError(f"config: margin must be in [0, 0.1), got {self.margin}", "config")
        if not 0 <= self.jerk_margin < 0.2:
            raise PlanningError(f"config: jerk_margin must be in [0, 0.2), got "
                                f"{self.jerk_margin}", "config")
        if not 0.5 <= self.stop_decel_fraction <= 1.0:
            raise PlanningError(f"config: stop_decel_fraction must be in [0.5, 1], got "
                                f"{self.stop_decel_fraction}", "config")
        if self.window < 16 or (self.sizes and max(self.sizes) > self.window):
            raise PlanningError("config: window must be >= 16 and >= every size", "config")
        if self.steering is not None and not isinstance(self.steering, SteeringLimits):
            raise PlanningError(f"config: steering must be a SteeringLimits or None, got "
                                f"{type(self.steering).__name__}", "config")
        if not 0 < self.steering_zone <= 1:
            raise PlanningError(f"config: steering_zone must be in (0, 1], got "
                                f"{self.steering_zone}", "config")

    def ipopt_options(self) -> dict:
        return {"print_level": 0, "sb": "yes", "tol": self.tol,
                "mu_oracle": "loqo", "min_refinement_steps": 0,
                "acceptable_tol": self.acceptable_tol, "acceptable_iter": 5,
                "max_iter": self.max_iter, "linear_solver": self.linear_solver,
                "mu_strategy": self.mu_strategy, "max_cpu_time": self.max_cpu_time,
                "max_wall_time": self.max_wall_time,
                # MUMPS without its (costly, here unneeded) row/column scalings
                "mumps_permuting_scaling": 0, "mumps_scaling": 0}


@dataclass(eq=False)
class Profile:
    """A planned profile sampled every ~ds m: arrays s (m, route arc length; on a closed route
    it keeps growing past the length), x, y, heading (rad), curvature (1/m), v (m/s),
    a_x = dv/dt, a_y = v^2 kappa (m/s^2), j_x, j_y (m/s^3), t (s from the start).

    started_outside: the start state was outside the OPM (``outside_reasons`` says which
    limits); the profile then returns inside as fast as the jerk limits allow and
    ``inside_from_s`` is where it is inside for good (s[0] when it started inside)."""
    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    v: np.ndarray
    a_x: np.ndarray
    a_y: np.ndarray
    j_x: np.ndarray
    j_y: np.ndarray
    t: np.ndarray
    opm: OPM | None = None
    speed_limit: np.ndarray | None = None
    solve_time_s: float = 0.0
    nlp_time_s: float = 0.0
    build_time_s: float = 0.0
    started_outside: bool = False
    outside_reasons: tuple[str, ...] = ()
    inside_from_s: float = 0.0
    status: str = ""
    iterations: int = 0
    nodes: int = 0
    windows: int = 0
    end: str = "stop"
    v0: float = 0.0
    a0: float = 0.0
    info: dict = field(default_factory=dict)
    steering: SteeringLimits | None = None

    @property
    def travel_time_s(self) -> float:
        return float(self.t[-1] - self.t[0])

    @property
    def length_m(self) -> float:
        return float(self.s[-1] - self.s[0])

    def __len__(self) -> int:
        return len(self.s)

    def columns(self) -> dict[str, np.ndarray]:
        return {c: getattr(self, c) for c in COLUMNS}

    def to_csv(self, path: str | Path) -> None:
        """Header s,x,y,heading,curvature,v,a_x,a_y,j_x,j_y,t; one row per sample."""
        with open(path, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(COLUMNS)
            cols = [getattr(self, c) for c in COLUMNS]
            for row in zip(*cols):
                w.writerow([f"{val:.6f}" for val in row])

    def transition_mask(self) -> np.ndarray:
        """True for samples after the declared transition (all, if it started inside)."""
        return self.s >= self.inside_from_s - 1e-9

    def violations(self, opm: OPM | None = None, include_transition: bool = False
                   ) -> dict[str, float]:
        """Worst excess over each limit in percent (<= 0: held), measured independently from
        s, x, y, v, t (check.py); 'speed' is against the speed limit and cap;
        'steering_rate' against the car's steering-rate limit at the speed (if the plan was
        made with steering limits). The declared transition of a plan that started outside
        is left out unless include_transition."""
        opm = opm or self.opm
        if opm is None:
            raise PlanningError("violations: no OPM given", "opm")
        mask = None if include_transition or not self.started_outside else self.transition_mask()
        return check.check_profile(self.s, self.x, self.y, self.v, self.t, opm,
                                   v_limit=self.speed_limit, a0=self.a0, mask=mask,
                                   steering=self.steering)

    def at(self, s: float) -> dict[str, float]:
        """Linear interpolation of every column at arc length s."""
        return {c: float(np.interp(s, self.s, getattr(self, c))) for c in COLUMNS}


def _outside(m: dict, opm: OPM, k: float, v: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """Per sample: does a measurement (check.measure) exceed a limit * k? A step value marks
    the samples at both of its ends."""
    bad = ((m["a_x"] > opm.a_x_max * k) | (m["a_x"] < opm.a_x_min * k)
           | (m["a_x_s"] > opm.a_x_max * k) | (m["a_x_s"] < opm.a_x_min * k)
           | (np.abs(m["a_y"]) > opm.a_y_max * k) | (np.abs(m["j_x"]) > opm.j_x_max * k)
           | (np.abs(m["j_y"]) > opm.j_y_max * k) | (v > limit * k))
    step = ((m["a_x_step"] > opm.a_x_max * k) | (m["a_x_step"] < opm.a_x_min * k)
            | (np.abs(m["j_y_step"]) > opm.j_y_max * k))
    bad[:-1] |= step
    bad[1:] |= step
    jstep = np.abs(m["j_x_step"]) > opm.j_x_max * k
    bad[:-2] |= jstep
    bad[1:-1] |= jstep
    bad[2:] |= jstep
    if "steering_rate" in m:
        bad |= np.abs(m["steering_rate"]) > np.asarray(m["steering_rate_max"]) * k
    return bad


def _violation(x, g, lbx, ubx, lbg, ubg) -> float:
    """Largest violation of a bound or a row by an NLP result x with rows g (IPOPT's own
    tolerance is scaled, so the raw point is checked here)."""
    viol = np.maximum(lbg - g, 0.0) + np.maximum(g - ubg, 0.0)
    xv = np.maximum(lbx - x, 0.0) + np.maximum(x - ubx, 0.0)
    return float(max(viol.max(initial=0.0), xv.max(initial=0.0)))


# -- the planner --------------------------------------------------------------------------------
@dataclass
class _Problem:
    """Everything about one plan() on the output grid (index i = sample)."""
    s: np.ndarray
    geo: dict
    kappa: np.ndarray
    dkappa: np.ndarray
    limit: np.ndarray          # speed limit incl. the cap
    vmax: np.ndarray           # node speed bound (limit, lateral), relaxed in a transition
    a_lo: np.ndarray
    a_hi: np.ndarray
    jy_bound: np.ndarray       # per-sample |j_y| bound (relaxed in a transition)
    jx_arr: np.ndarray         # per-sample |j_x| bound
    ay_arr: np.ndarray         # per-sample |a_y| bound
    lim: dict                  # planned (margined) limits
    spacing: float
    v_safe: np.ndarray         # speed from which the rest can still be driven (window ends)
    v_env: np.ndarray          # upper bound of the speed (forward-backward)
    transition_end: int        # sample index where a transition ends (0: none)
    outside: tuple[str, ...]
    opm: OPM
    st_c0: np.ndarray | None = None    # steering-rate rows |rate| <= c0 + c1 v (inf: no row)
    st_c1: np.ndarray | None = None
    st_dk: np.ndarray | None = None    # dkappa/ds the steering rows use (dkappa_pk)
    kappa_pk: np.ndarray | None = None   # largest |kappa| of the path near each sample (signed)
    dkappa_pk: np.ndarray | None = None  # largest |dkappa/ds| near each sample (signed)
    #: the j_y rows' points (_curvature_peaks): the path's kappa, dkappa/ds at each sample
    #: (2, samples), and one point inside each step: its place (0..1), kappa, dkappa/ds
    #: (3, steps)
    jy_point: tuple | None = None
    jy_base: np.ndarray | None = None  # jy_bound before the body-frame headroom
    h_cap: np.ndarray | None = None    # longest NLP segment at each sample (grid.ramp_cap)
    st_zone: np.ndarray | None = None  # samples where the rate may come near its limit


class VelocityPlanner:
    """Minimum-time velocity profiles under an OPM. Reusable: the NLPs it builds are kept."""

    def __init__(self, config: PlannerConfig | None = None):
        self.config = config or PlannerConfig()
        self.config.validate()
        self._cache = TemplateCache(self.config.ipopt_options())
        self._lock = threading.Lock()
        # the last plan's window solutions (primal-dual), for a warm start of the next plan
        # of the same route and OPM: {"key": ..., "windows": {window key: (x, lam_x, lam_g)}}
        self._memory: dict = {"key": None, "windows": {}}
        self._collect: dict = {}

    # -- public -------------------------------------------------------------------------------
    def warm_up(self, sizes: Sequence[int] | None = None) -> float:
        """Build the NLPs now, and their warm-start solvers (seconds taken), so that no
        plan() after it builds anything."""
        t0 = time.perf_counter()
        for n in sizes or self.config.sizes:
            self._cache.warm(self._cache.get(int(n)))
        return time.perf_counter() - t0

    @property
    def build_seconds(self) -> float:
        """Wall time this planner has spent building NLPs so far (s)."""
        return self._cache.built_s

    def unbuilt_sizes(self, near: int | None = None) -> list[int]:
        """The configured NLP sizes not built yet; with ``near``, nearest to it first (a
        replan needs about as many nodes as the plan before it, more in a transition)."""
        built = set(self._cache.sizes())
        todo = [n for n in self.config.sizes if n not in built]
        if near is not None:
            todo.sort(key=lambda n: (abs(n - near), n))
        return todo

    def plan(self, route: Route, opm: OPM, v0: float = 0.0, a0: float = 0.0, s0: float = 0.0,
             end: str = "stop", length: float | None = None,
             fallback_opm: OPM | None = None) -> Profile:
        """The minimum-time profile from arc length s0 (state v0, a0) to the end of the route
        (open), one lap (closed), or s0 + length. end='stop' comes to rest there; 'free'
        leaves the final speed free.

        A start state outside ``opm`` is brought inside as fast as the jerk limits allow
        (``started_outside``, ``inside_from_s``). If the state is inside but the route ahead
        cannot be driven within ``opm`` from it (e.g. a gentler preference chosen just before
        a sharp curve), the plan fails, unless ``fallback_opm`` (the preference in force until
        now) is given: then the more lenient of the two applies for the stopping distance and
        ``opm`` after it, flagged as started outside ('infeasible_from_state').

        Raises PlanningError for bad input or a failed solve; never returns a profile that
        the independent check finds outside the limits (config.verify)."""
        with self._lock:
            t_start = time.perf_counter()
            attempts = [(None, False)]
            if isinstance(v0, (int, float)) and not isinstance(v0, bool) and v0 > 0:
                # a moving start state may sit on the edge of a jerk limit, and the grid of
                # the new plan samples that edge a little differently: then allow the state's
                # own jerks over the first metres (declared as a transition)
                attempts.append((None, True))
                if fallback_opm is not None:
                    if not isinstance(fallback_opm, OPM):
                        raise PlanningError("fallback_opm must be an OPM", "opm")
                    try:
                        fallback_opm.validate()
                    except OPMError as exc:
                        raise PlanningError(f"fallback OPM does not validate: {exc}",
                                            "opm") from exc
                    attempts.append((fallback_opm, True))
            prob = None
            skipped = ""
            if len(attempts) == 3:
                # the fallback is there: decide up front whether the new OPM can be met from
                # this state at all (a braking test, no solver); if not, go straight to the
                # fallback instead of letting two solves fail first (each as long as a plan)
                prob = self._setup(route, opm, v0, a0, s0, end, length)
                over = self._overshoot(prob, float(v0), float(a0))
                if over is not None:
                    attempts = attempts[2:]
                    prob = None
                    skipped = (f"infeasible_from_state predicted: braking at once within "
                               f"the new OPM still exceeds the speed bound at "
                               f"s={over:.1f} m")
            tried = []
            for i, (fb, ease) in enumerate(attempts):
                tried.append("fallback" if fb is not None else "ease" if ease else "plain")
                try:
                    prof = self._plan(route, opm, v0, a0, s0, end, length, fb, ease,
                                      prob=prob if i == 0 else None)
                    break
                except PlanningError as exc:
                    if exc.reason != "solver" or i == len(attempts) - 1:
                        raise
            prof.solve_time_s = time.perf_counter() - t_start
            prof.info["attempts"] = tried
            if skipped:
                prof.info["skipped"] = skipped
            return prof

    def _overshoot(self, prob: _Problem, v0: float, a0: float) -> float | None:
        """A necessary condition of feasibility, without the solver: brake from (v0, a0)
        as early and as hard as prob's bounds allow (the acceleration falls at the jerk
        limit to a_x_min; the lateral jerk, which can only make braking harder, is ignored),
        which gives the lowest speed any plan can have at each sample. The first s where
        even that exceeds the node speed bound (more than 1 % + 0.05 m/s): the NLP is
        infeasible from this state. None: no such s (the NLP may still fail)."""
        s = prob.s - prob.s[0]
        vmax, a_lo, jx = prob.vmax, prob.a_lo, prob.jx_arr
        n = len(s)
        dt = 0.01
        v, a, pos, i = v0, a0, 0.0, 0
        for _ in range(200000):
            if v <= 0.0 or i >= n - 1:
                return None
            floor = min(a_lo[i], a)
            a_new = max(a - jx[i] * dt, floor)
            v_new = max(v + 0.5 * (a + a_new) * dt, 0.0)
            pos += 0.5 * (v + v_new) * dt
            a, v = a_new, v_new
            while i < n - 1 and s[i + 1] <= pos:
                i += 1
                if v > vmax[i] * 1.01 + 0.05 and i > prob.transition_end:
                    return float(prob.s[i])
        return None

    def _plan(self, route, opm, v0, a0, s0, end, length, fallback, ease=False,
              prob: _Problem | None = None) -> Profile:
        built_before = set(self._cache.sizes())
        if prob is None:
            prob = self._setup(route, opm, v0, a0, s0, end, length, fallback, ease)
        key = self._memory_key(route, opm, fallback, ease)
        if self._memory["key"] != key:
            self._memory = {"key": None, "windows": {}}
        self._collect = {}
        nodes_v, nodes_a, nodes, stats = self._solve(prob, float(v0), float(a0), end)
        prof = self._output(prob, nodes, nodes_v, nodes_a, opm, end, float(v0), float(a0))
        built = set(self._cache.sizes()) - built_before
        prof.build_time_s = stats["build_time"] if built else 0.0
        prof.nlp_time_s = stats["nlp_time"]
        prof.iterations = stats["iterations"]
        prof.windows = stats["windows"]
        prof.nodes = len(nodes)
        prof.status = stats["status"]
        prof.info.update({"grid_nodes": len(nodes), "spacing": prob.spacing,
                          "window_status": stats["window_status"],
                          "refinements": stats["refinements"],
                          "solves": stats.get("solves", 0)})
        prof.info["warm_windows"] = stats.get("warm", 0)
        prof.info["warm_iterations"] = stats.get("warm_iterations", 0)
        if self.config.verify:
            self._verify(prof, opm)
        self._memory = {"key": key, "windows": self._collect}
        self._collect = {}
        return prof

    @staticmethod
    def _memory_key(route: Route, opm: OPM, fallback, ease) -> tuple:
        """What must be equal for a window solution to be a warm start of the next plan:
        the route (this object, and its geometry by checksum) and the preferences."""
        geo = (route.length, float(np.sum(route.curvature)), float(np.sum(route.x)),
               float(np.sum(route.speed_limit)), route.closed)
        return (id(route), geo, opm, fallback, ease)

    # -- setup --------------------------------------------------------------------------------
    def _setup(self, route, opm, v0, a0, s0, end, length, fallback=None, ease=False
               ) -> _Problem:
        cfg = self.config
        if not isinstance(route, Route):
            raise PlanningError(f"route must be a Route, got {type(route).__name__}", "route")
        if not isinstance(opm, OPM):
            raise PlanningError(f"opm must be an OPM, got {type(opm).__name__}", "opm")
        try:
            opm.validate()
        except OPMError as exc:
            raise PlanningError(f"OPM does not validate: {exc}", "opm") from exc
        for name, val in (("v0", v0), ("a0", a0), ("s0", s0)):
            if isinstance(val, bool) or not isinstance(val, (int, float, np.floating, np.integer)) \
                    or not math.isfinite(float(val)):
                raise PlanningError(f"{name} must be a finite number, got {val!r}", "state")
        v0, a0, s0 = float(v0), float(a0), float(s0)
        if v0 < 0:
            raise PlanningError(f"v0 must be >= 0 (no reversing), got {v0:g}", "state")
        if end not in ENDS:
            raise PlanningError(f"end must be one of {', '.join(ENDS)}, got {end!r}", "state")
        if route.closed:
            s_begin = s0 % route.length
            span = route.length if length is None else float(length)
        else:
            if not 0.0 <= s0 < route.length:
                raise PlanningError(f"s0 = {s0:g} m is outside the route (0 to "
                                    f"{route.length:.1f} m)", "state")
            s_begin = s0
            span = route.length - s0 if length is None else min(float(length), route.length - s0)
        if not (math.isfinite(span) and span > 0):
            raise PlanningError(f"length must be positive, got {length!r}", "state")
        if span < 2.0 * cfg.ds:
            raise PlanningError(f"only {span:.2f} m of route left from s0 = {s0:g} m: need at "
                                f"least {2 * cfg.ds:g} m to plan", "state")
        nseg = max(int(round(span / cfg.ds)), 2)
        spacing = span / nseg
        rel = spacing * np.arange(nseg + 1)
        # a jerk-limited start from (or stop at) rest happens within the first metre: sample
        # the first/last rest_length m rest_refine times finer so the profile can show it
        fine = spacing / cfg.rest_refine
        L = cfg.rest_length
        if cfg.rest_refine > 1 and span > 3 * L:
            nf = int(round(L / fine))
            # and, with rest_grade, graded geometrically towards rest (see _rest_head)
            uniform = np.linspace(0.0, L, nf + 1)
            if v0 < 0.5:
                head = (self._rest_head(fine, L, opm.a_x_max, opm.j_x_max) if cfg.rest_grade
                        else uniform)
                rel = np.concatenate([head, rel[rel > L + 0.5 * fine]])
            if end == "stop":
                head = (self._rest_head(fine, L, -opm.a_x_min, opm.j_x_max) if cfg.rest_grade
                        else uniform)
                rel = np.concatenate([rel[rel < span - L - 0.5 * fine], span - head[::-1]])
        s = s_begin + rel
        geo = route.sample(s)
        kappa = geo["curvature"].copy()
        # where the graded rest ends sample the route millimetres apart, the circle through
        # neighbouring samples is rounding noise: take the route's own curvature there
        # (interpolated from its regular samples)
        gap = np.minimum(np.diff(s, prepend=-np.inf), np.diff(s, append=np.inf))
        tiny = gap < GRADED_CURVATURE_STEP
        if tiny.any():
            q = np.mod(s[tiny], route.length) if route.closed else s[tiny]
            kappa[tiny] = np.interp(q, route.s, route.curvature,
                                    period=route.length if route.closed else None)
            geo = dict(geo, curvature=kappa.copy())
        # the last sample has one neighbour: whoever re-measures the curvature there from x, y
        # can only copy the neighbour's; plan for the larger of the two (the first sample is
        # the given state, left as it is)
        if abs(kappa[-2]) > abs(kappa[-1]):
            kappa[-1] = kappa[-2]
        dk = np.gradient(kappa, s)
        # the continuous path's curvature peaks and changes faster between the samples than
        # the samples show: the steering rows take the largest |kappa|, |kappa'| near each
        # sample, the j_y rows the path's own values at their points (_curvature_peaks)
        k_pk, dk_pk, jy_point = self._curvature_peaks(route, s, kappa, dk)
        m = 1.0 - cfg.margin
        mj = 1.0 - max(cfg.margin, cfg.jerk_margin)
        lim = {"a_hi": opm.a_x_max * m, "a_lo": opm.a_x_min * m, "ay": opm.a_y_max * m,
               "jx": opm.j_x_max * mj, "jy": opm.j_y_max * mj}
        n_s = len(s)
        limit = np.minimum(geo["speed_limit"], cfg.v_max)
        a_lo = np.full(n_s, lim["a_lo"])
        a_hi = np.full(n_s, lim["a_hi"])
        ay_arr = np.full(n_s, lim["ay"])
        jx_arr = np.full(n_s, lim["jx"])
        jy_bound = np.full(n_s, lim["jy"])
        outside = []
        transition_end = 0
        if fallback is not None:
            # the more lenient of the two preferences for the stopping distance, then opm
            dec = -min(opm.a_x_min, fallback.a_x_min)
            reach = v0 * v0 / (2 * dec) + v0 * dec / min(opm.j_x_max, fallback.j_x_max) + 20.0
            blend = (s - s[0]) <= reach
            a_lo[blend] = min(opm.a_x_min, fallback.a_x_min) * m
            a_hi[blend] = max(opm.a_x_max, fallback.a_x_max) * m
            ay_arr[blend] = max(opm.a_y_max, fallback.a_y_max) * m
            jx_arr[blend] = max(opm.j_x_max, fallback.j_x_max) * m
            jy_bound[blend] = max(opm.j_y_max, fallback.j_y_max) * m
            transition_end = int(np.flatnonzero(blend)[-1])
            outside.append("infeasible_from_state")
        vlat = np.sqrt(ay_arr / np.maximum(np.abs(kappa), 1e-12))
        vmax = np.minimum(limit * m, vlat)
        if end == "stop" and cfg.stop_decel_fraction < 1.0:
            self._stop_reserve(s, vmax, a_lo, lim, cfg.stop_decel_fraction)
        # -- the start state against the (unmargined) OPM and the limits
        jy0 = v0 * (2.0 * a0 * kappa[0] + v0 * v0 * dk[0])
        if a0 > opm.a_x_max * (1 + 1e-9):
            outside.append("a_x_max")
        if a0 < opm.a_x_min * (1 + 1e-9):
            outside.append("a_x_min")
        if v0 * v0 * abs(kappa[0]) > opm.a_y_max * (1 + 1e-9):
            outside.append("a_y_max")
        if abs(jy0) > opm.j_y_max * (1 + 1e-9):
            outside.append("j_y_max")
        if v0 > limit[0] * (1 + 1e-9):
            outside.append("speed")
        needs = (v0 > vmax[0] or a0 > a_hi[0] or a0 < a_lo[0] or abs(jy0) > jy_bound[0])
        if needs:
            transition_end = max(transition_end, self._transition(
                s, kappa, dk, vmax, a_lo, a_hi, jy_bound, lim, v0, a0, jy0))
        if ease:
            # the state's own jerks over the first metres (it cannot change them at once)
            k = min(cfg.ease_samples, n_s - 1)
            f = 1.0 + cfg.ease_jerk
            jy_bound[: k + 1] = np.maximum(jy_bound[: k + 1],
                                           np.maximum(abs(jy0) * f, jy_bound[: k + 1] * f))
            jx_arr[: k + 1] *= f
            transition_end = max(transition_end, k)
            outside.append("jerk_edge")
        v_end = 0.0 if end == "stop" else None
        v_env = forward_backward(s - s[0], np.maximum(vmax, 0.0), lim["a_hi"], lim["a_lo"],
                                 v0, v_end)
        v_env[0] = v0
        if end == "stop":
            # can it stop at all? (an upper bound: without jerk limits)
            need = v0 * v0 / (2.0 * -lim["a_lo"])
            if need > span * 1.0001 and v0 > 0:
                raise PlanningError(f"cannot stop within the {span:.1f} m left from "
                                    f"{v0:.2f} m/s at a_x_min = {opm.a_x_min:g} m/s^2", "state")
        # speed from which the rest of the route can still be driven with some jerk room
        v_safe = forward_backward(s - s[0], np.maximum(vmax, 0.0), 1e9, 0.6 * lim["a_lo"],
                                  None, v_end)
        jy_base = jy_bound.copy()
        self._body_frame_headroom(kappa, dk, v_env, lim, jx_arr, jy_bound)
        dk_st = dk_pk
        st_c0, st_c1, st_zone, v_st = self._steering_bounds(k_pk, dk_st, vmax, v_env, a_lo,
                                                            a_hi, transition_end)
        # where a_x must turn: the kinks of an envelope that also knows the speeds at which
        # the lateral jerk or the steering rate alone would bind (at constant speed, v^3
        # |kappa'| = j_y and the rate's own bound; an estimate, not a bound: it only places
        # nodes)
        v_jy = np.cbrt(jy_bound / np.maximum(np.abs(dk_pk), 1e-12))
        v_turn = forward_backward(s - s[0], np.maximum(np.minimum(vmax, np.minimum(v_jy, v_st)),
                                                       0.0), lim["a_hi"], lim["a_lo"], v0, v_end)
        h_cap = ramp_cap(s, v_turn, lim["a_lo"], lim["a_hi"], lim["jx"], cfg.ramp_parts)
        return _Problem(s=s, geo=geo, kappa=kappa, dkappa=dk, kappa_pk=k_pk, dkappa_pk=dk_pk,
                        jy_point=jy_point, h_cap=h_cap, limit=limit, vmax=vmax,
                        a_lo=a_lo, a_hi=a_hi, jy_bound=jy_bound, jx_arr=jx_arr, ay_arr=ay_arr,
                        lim=lim, spacing=spacing,
                        v_safe=v_safe, v_env=v_env, transition_end=transition_end,
                        outside=tuple(outside), opm=opm, st_c0=st_c0, st_c1=st_c1,
                        st_zone=st_zone, st_dk=dk_st, jy_base=jy_base)

    def _curvature_peaks(self, route: Route, s, kappa, dk):
        """The path between the samples (docs/planner.md, "Between the samples"): per
        sample, the curvature and dkappa/ds of largest magnitude (signed) on the continuous
        path within half a step of it (the stretch the sample stands for), never smaller in
        magnitude than the samples' own kappa, dk; and the j_y rows' points (_Problem.jy_point):
        the path's kappa, dkappa/ds at each sample, and per step the point of steepest
        dkappa/ds inside it (the middle if the steepest is an end; the samples' own
        (kappa_i+1 - kappa_i) / step at the middle where that is steeper). From
        Route.curvature_fine at curvature_sub points per step; curvature_sub <= 1: the
        samples' own values."""
        sub = int(self.config.curvature_sub)
        step_dk = np.diff(kappa) / np.diff(s)
        if sub <= 1 or len(s) < 2:
            pt = np.stack([np.full(len(step_dk), 0.5), 0.5 * (kappa[1:] + kappa[:-1]), step_dk])
            return kappa, dk, (np.stack([kappa, dk]), pt)
        sub += sub % 2               # even: the step's middle is a point
        frac = np.arange(sub + 1)[:, None] / sub
        sf = s[None, :-1] + frac * np.diff(s)[None, :]        # (sub + 1, steps)
        kf, dkf = route.curvature_fine(sf)

        def peak(vals):
            hi, lo = vals.max(axis=0), vals.min(axis=0)
            return np.where(hi >= -lo, hi, lo)

        def larger(a, b):
            return np.where(np.abs(a) >= np.abs(b), a, b)

        half = sub // 2
        n = len(s)
        k_pk, dk_pk = kappa.copy(), dk.copy()
        for vals, out in ((kf, k_pk), (dkf, dk_pk)):
            right = peak(vals[:half + 1])        # sample i's half of step i
            left = peak(vals[half:])             # sample i+1's half of step i
            near = np.empty(n)
            near[:-1] = right
            near[-1] = left[-1]
            near[1:-1] = larger(near[1:-1], left[:-1])
            out[:] = larger(out, near)
        # the j_y rows' points: the samples (the path's own kappa, kappa' there) and one
        # inside each step: where the path's kappa' is steepest if that is inside the step,
        # else its middle; the samples' own difference (at the middle, with their mean
        # curvature) where that is the steeper
        node = np.stack([np.append(kf[0], kf[-1, -1]), np.append(dkf[0], dkf[-1, -1])])
        cols = np.arange(dkf.shape[1])
        i = np.argmax(np.abs(dkf), axis=0)
        i = np.where((i == 0) | (i == sub), half, i)
        pt = np.stack([i / sub, kf[i, cols], dkf[i, cols]])
        fd = np.abs(step_dk) > np.abs(pt[2])
        pt[:, fd] = np.stack([np.full(fd.sum(), 0.5), 0.5 * (kappa[1:] + kappa[:-1])[fd],
                              step_dk[fd]])
        return k_pk, dk_pk, (node, pt)

    def _rest_head(self, fine: float, L: float, a_max: float, j_max: float) -> np.ndarray:
        """Sample positions (m from the rest end) over the first L m of a start from rest (a
        stop, mirrored): fine spacing, graded geometrically towards rest over the jerk phase.

        A jerk-limited start has a_x ~ s^(1/3) until a_x_max (at s = a^3 / (6 j^2)), which
        the NLP's a_x linear in s on a segment (its jerk row: the slope times the largest v
        there) follows only on segments whose ends have a length ratio s_k+1 / s_k near 1:
        a segment from rest allows a third of the jerk, ratio 2 0.8 of it, 1.2 0.94. So the
        positions grow by rest_grade_ratio from rest_grade_first up to 1.5 times the jerk
        phase (at most a third of a window of nodes: a coarser ratio then), then the fine
        spacing. Uniform fine samples alone cost ~0.5 s per end against the analytic start."""
        cfg = self.config
        first = cfg.rest_grade_first
        s_jerk = min(max(1.5 * a_max ** 3 / (6.0 * j_max ** 2), 2.0 * first), L / 2)
        n_max = max(4, cfg.window // 3)
        ratio = max(cfg.rest_grade_ratio, (s_jerk / first) ** (1.0 / n_max))
        g = first * ratio ** np.arange(int(np.ceil(np.log(s_jerk / first) / np.log(ratio))) + 1)
        g = g[g < s_jerk + 1e-12]
        tail = np.arange(g[-1] + fine, L + 1e-9, fine)
        head = np.concatenate([[0.0], g, tail])
        head[-1] = L
        if len(head) > 2 and head[-1] - head[-2] < 0.25 * fine:
            head = np.delete(head, -2)
        return head

    def _body_frame_headroom(self, kappa, dk, v_env, lim, jx_arr, jy_bound) -> None:
        """Room in the jerk bounds (in place) for what the plan's path-frame jerks leave out.
        The occupant (the IMU) sits at the centre of gravity, whose velocity leaves the body's
        x axis by the side slip beta = b(v) kappa (SteeringLimits.slip_per_curvature: l_r, the
        CG's distance ahead of the rear axle, at low speed; the tyres' slip takes it through
        zero at 12.9 m/s). So a_x,body = a_t - v^2 kappa beta and a_y,body = v^2 kappa + a_t
        beta, whose extra jerks are ~ 2 |b| v^3 |kappa dkappa/ds| (x) and |b| v |a_t|
        |dkappa/ds| (y). They are bounded with the speed envelope v_env (an upper bound on the
        plan's speed) and |a_t| <= the a_x limits, and taken off the bounds, down to
        BODY_FLOOR of them. They matter in tight turns at low speed: 0.1-0.2 m/s^3 in the
        R 6.3 m corners of the real roads at 2-3 m/s, where the true j_x at the exits was
        0.60-0.64 against a plan at 0.552 (docs/planner.md, "Jerk in tight turns")."""
        st = self.config.steering
        if st is None or st.cg_to_rear <= 0.0:
            return
        v = np.maximum(np.asarray(v_env, float), 0.0)
        b = np.abs(st.slip_per_curvature(v))
        kk, dd = np.abs(kappa), np.abs(dk)
        d_jx = 2.0 * b * v ** 3 * kk * dd
        jx_arr[:] = np.maximum(jx_arr - d_jx, BODY_FLOOR * jx_arr)
        jy_bound[:] = self._body_jy(jy_bound, v_env, dk, lim)

    def _body_jy(self, jy_bound, v_env, dk, lim):
        """The j_y bound less the body frame's extra lateral jerk |b(v)| v |a_t| |dkappa/ds|
        (_body_frame_headroom), at points with the envelope's speed v_env and the path's
        dkappa/ds dk there; down to BODY_FLOOR of the bound."""
        st = self.config.steering
        if st is None or st.cg_to_rear <= 0.0:
            return np.asarray(jy_bound, float)
        v = np.maximum(np.asarray(v_env, float), 0.0)
        a_t = max(lim["a_hi"], -lim["a_lo"])
        d_jy = np.abs(st.slip_per_curvature(v)) * v * a_t * np.abs(dk)
        return np.maximum(jy_bound - d_jy, BODY_FLOOR * jy_bound)

    @staticmethod
    def _stop_reserve(s, vmax, a_lo, lim, fraction: float) -> None:
        """The final stop brakes at most ``fraction`` of the OPM's deceleration: a_lo is
        raised over the last stretch from which the fastest the car may be there (vmax)
        needs the whole stretch to stop at that deceleration (jerk-limited). The rest of the
        OPM's deceleration is the controller's, to bring a car late on the plan (a lagging
        brake, a heavier car) to rest at the end inside the OPM."""
        dec, jx = -lim["a_lo"] * fraction, lim["jx"]
        to_end = s[-1] - s
        need = vmax ** 2 / (2.0 * dec) + vmax * dec / jx
        reach = float(np.max(np.where(need >= to_end, to_end, 0.0)))
        a_lo[to_end <= reach] = np.maximum(a_lo[to_end <= reach], lim["a_lo"] * fraction)

    def _steering_bounds(self, kappa, dk, vmax, v_env, a_lo, a_hi, transition_end):
        """The steering-rate rows' bounds at each sample: |rate| <= c0 + c1 v, and where the
        rate can come near its limit (docs/planner.md, "Steering rate").

        The limit is a table over speed (piecewise linear). The row uses one straight line
        c0 + c1 v of it per sample: with a convex table (the safety layer's wind-up table
        falls with speed, ever less steeply) every piece's line lies below the table
        everywhere, so the row is never more lenient than the limit at whatever speed the
        NLP picks, and it is exact on that piece. The piece is the one holding the speed at
        which the rate alone would bind there (the envelope's rate equal to the limit),
        capped by the speed envelope. A table that is not convex gets c1 = 0 and c0 its
        minimum over [0, v_ub], v_ub the envelope (conservative, exact only at v_ub). Rows
        where even the envelope's rate stays below steering_zone of the limit at v_ub are
        left out (+-inf); they get one-sample NLP segments where they are kept. Returns c0,
        c1, the zone and the speed at which the rate alone binds there (inf elsewhere)."""
        st = self.config.steering
        n = len(kappa)
        if st is None:
            return np.full(n, np.inf), np.zeros(n), np.zeros(n, bool), np.full(n, np.inf)
        v_ub = np.maximum(v_env, 0.0).copy()
        if transition_end > 0:
            te = transition_end + 1
            v_ub[:te] = np.maximum(v_ub[:te], vmax[:te])
        m = 1.0 - self.config.margin
        a_abs = np.maximum(np.abs(a_lo), np.abs(a_hi))
        K, L = st.understeer_gradient, st.wheelbase

        def env(v):
            return v * (L + K * v * v) * np.abs(dk) + 2.0 * abs(K) * v * np.abs(kappa) * a_abs

        sp = np.asarray(st.rate_speed, float)
        rm = (1.0 - st.rate_margin) * np.asarray(st.rate_max, float)
        slopes = np.diff(rm) / np.diff(sp) if len(sp) > 1 else np.zeros(0)
        convex = len(sp) > 1 and bool(np.all(np.diff(slopes) >= -1e-12)) and sp[0] <= 0.0
        if convex:
            # the speed where env(v) = max_rate(v) (env rises, the table falls): bisection
            lo_v, hi_v = np.zeros(n), v_ub.copy()
            for _ in range(30):
                mid = 0.5 * (lo_v + hi_v)
                over = env(mid) > st.max_rate(mid)
                hi_v = np.where(over, mid, hi_v)
                lo_v = np.where(over, lo_v, mid)
            v_est = np.minimum(hi_v, v_ub)
            # the table's piece at v_est (flat beyond the last breakpoint: slope 0)
            j = np.clip(np.searchsorted(sp, v_est, side="right") - 1, 0, len(sp) - 1)
            c1 = np.where(j < len(slopes), slopes[np.minimum(j, len(slopes) - 1)], 0.0)
            c1 = np.where(v_est >= sp[-1], 0.0, c1)
            c0 = rm[j] - c1 * sp[j]
        else:
            r = st.max_rate(v_ub)
            for bp in st.rate_speed:     # the table's minimum on [0, v_ub]
                r = np.where(bp < v_ub, np.minimum(r, st.max_rate(bp)), r)
            c0, c1 = r, np.zeros(n)
            v_est = v_ub
        zone = env(v_ub) >= self.config.steering_zone * st.max_rate(v_ub)
        if transition_end > 0:
            # a declared transition (exempt from the OPM check) has no steering rows
            zone[: transition_end + 1] = False
        return (np.where(zone, c0 * m, np.inf), np.where(zone, c1 * m, 0.0), zone,
                np.where(zone, v_est, np.inf))

    def _transition(self, s, kappa, dk, vmax, a_lo, a_hi, jy_bound, lim, v0, a0, jy0) -> int:
        """Relax the bounds along the fastest jerk-limited return to the OPM (braking if the
        speed is too high for the curve or the limit). Simulated in time with 80 % of the
        jerk limit, so the NLP (which may use all of it) has room. Returns the sample index
        where the simulated return is inside."""
        jx = 0.8 * lim["jx"]
        jyl = 0.9 * lim["jy"]
        d = s - s[0]
        dt = 0.01
        v, a, pos = v0, a0, 0.0
        v_env = np.full(len(s), np.nan)
        a_env = np.full(len(s), np.nan)
        jy_env = np.zeros(len(s))
        v_env[0], a_env[0], jy_env[0] = v0, a0, jy0
        i = 0
        end_i = len(s) - 1
        steps = 0
        inside_since = None
        while i < len(s) - 1 and steps < 400000:
            steps += 1
            kk = np.interp(pos, d, kappa)
            dkk = np.interp(pos, d, dk)
            vm = np.interp(pos, d, vmax)
            too_fast = v > vm
            target = lim["a_lo"] if too_fast else min(max(a, lim["a_lo"]), lim["a_hi"])
            if too_fast:
                # do not brake harder than the lateral jerk allows: |v (2 a k + v^2 k')| <= jy
                if abs(kk) > 1e-9 and v > 0.1:
                    lo = (-jyl / v - v * v * dkk) / (2 * kk)
                    hi = (jyl / v - v * v * dkk) / (2 * kk)
                    a_min_jy = min(lo, hi)
                    target = max(target, min(a_min_jy, 0.0))
            jj = 0.0 if abs(a - target) < 1e-9 else (-jx if a > target else jx)
            step = dt if jj == 0.0 else min(dt, abs(target - a) / jx)
            step = max(step, 1e-4)
            ds = v * step + 0.5 * a * step ** 2 + jj * step ** 3 / 6.0
            v_new = v + a * step + 0.5 * jj * step ** 2
            if v_new < 0.0:
                v_new = 0.0
            pos += max(ds, 0.0)
            a = a + jj * step
            v = v_new
            while i < len(s) - 1 and d[i + 1] <= pos:
                i += 1
                v_env[i], a_env[i] = v, a
                jy_env[i] = v * (2 * a * kappa[i] + v * v * dk[i])
            inside = (v <= vm * (1 - 1e-3) and lim["a_lo"] - 1e-9 <= a <= lim["a_hi"] + 1e-9
                      and abs(v * (2 * a * kk + v * v * dkk)) <= lim["jy"])
            if inside:
                if inside_since is None:
                    inside_since = pos
                if pos - inside_since > 2.0 * (s[1] - s[0]):
                    end_i = i
                    break
            else:
                inside_since = None
            if v <= 0.0:
                end_i = i
                break
        end_i = max(end_i, 1)
        sel = slice(0, end_i + 1)
        ve = np.where(np.isnan(v_env[sel]), vmax[sel], v_env[sel])
        ae = np.where(np.isnan(a_env[sel]), a_hi[sel], a_env[sel])
        slack = 0.02 + 0.01 * ve
        vmax[sel] = np.maximum(vmax[sel], ve + slack)
        a_hi[sel] = np.maximum(a_hi[sel], ae + 0.02)
        ae_lo = np.where(np.isnan(a_env[sel]), a_lo[sel], a_env[sel])
        a_lo[sel] = np.minimum(a_lo[sel], ae_lo - 0.02)
        jy_bound[sel] = np.maximum(jy_bound[sel], 1.1 * np.abs(jy_env[sel]) + 0.02)
        jy_bound[0] = max(jy_bound[0], abs(jy0) * 1.001 + 1e-6)
        return int(end_i)

    # -- solving ------------------------------------------------------------------------------
    def _grid(self, prob: _Problem, lo: int, hi: int, force: np.ndarray) -> np.ndarray:
        """NLP nodes on samples lo..hi (both included), one sample per node where forced."""
        cfg = self.config
        lim = prob.lim
        sel = slice(lo, hi + 1)
        a_abs = float(max(np.max(prob.a_hi), -np.min(prob.a_lo)))
        if prob.st_zone is not None and prob.st_zone.any():
            force = force | prob.st_zone
        nodes = place_nodes(prob.kappa[sel], prob.dkappa_pk[sel], prob.v_env[sel],
                            prob.limit[sel], lim["ay"], lim["jy"], a_abs, lim["a_hi"],
                            prob.spacing, cfg.h_max, cfg.accuracy,
                            fine_until=max(prob.transition_end - lo, 0),
                            force=force[sel], a_weight=cfg.jerk_zone_accel,
                            ay_span=cfg.a_y_span, j_x=lim["jx"], bulge_tol=4 * cfg.margin,
                            kappa_peak=prob.kappa_pk[sel], h_cap=prob.h_cap[sel])
        return nodes + lo

    def _solve(self, prob: _Problem, v0: float, a0: float, end: str):
        """Windows over the node grid; each window is checked independently at the output
        resolution and, where a limit is exceeded, re-gridded finer and solved again."""
        cfg = self.config
        lim = prob.lim
        N = len(prob.s) - 1
        force = np.zeros(N + 1, bool)
        if prob.transition_end > 0:
            # one sample per node around a transition's end, where the limits change (what
            # the refinement would do there, up front)
            te = prob.transition_end
            force[max(te - 2, 0):min(te + 3, N + 1)] = True
        nodes = self._grid(prob, 0, N, force)
        stats = {"nlp_time": 0.0, "build_time": 0.0, "iterations": 0, "windows": 0,
                 "status": "", "window_status": [], "refinements": 0}
        sizes = sorted(cfg.sizes)
        W = cfg.window
        overlap = self._overlap(prob, None)
        out_v: list[float] = []
        out_a: list[float] = []
        out_nodes: list[int] = []
        start = 0          # sample where the current window starts (a node)
        vs, as_ = v0, a0
        guess = None
        while True:
            for attempt in range(cfg.max_refinements + 1):
                gi = int(np.searchsorted(nodes, start))
                remaining = len(nodes) - 1 - gi
                # the rest in one window if it fits, or if it is shorter than the overlap
                # (nodes dense there, e.g. a stop's graded last metres after small windows):
                # a window cannot commit anything then, and a later start inside the dense
                # stretch would be ill-posed; that size is built if it is not one of sizes
                final = remaining <= W or prob.s[-1] - prob.s[nodes[gi]] <= overlap
                if final:
                    size = next((sz for sz in sizes if sz >= remaining), remaining)
                    win = refine_to(nodes[gi:], size)
                else:
                    win = nodes[gi:gi + W + 1]
                v, a = self._solve_window(prob, win, vs, as_, end if final else "window",
                                          stats, guess=guess)
                if final:
                    c = len(win) - 1
                else:
                    # commit up to the stopping distance from this window's own top speed
                    # before its end (the end bound cannot reach further back)
                    cands = np.flatnonzero(prob.s[win] <= prob.s[win[-1]]
                                           - self._overlap(prob, win))
                    c = int(cands[-1]) if len(cands) else 0
                    c = min(max(c, W // 4), W - 1)
                bad = self._exceeded(prob, win, v, a, c, final)
                if not bad.any() or attempt == cfg.max_refinements:
                    break
                # refine around the samples that exceeded and solve this window again
                stats["refinements"] += 1
                pad = 2
                idx = np.flatnonzero(bad)
                for i in idx:
                    force[max(i - pad, 0):min(i + pad, N) + 1] = True
                lo, hi = int(win[0]), int(win[-1])
                sub = self._grid(prob, lo, hi, force)
                nodes = np.concatenate([nodes[nodes < lo], sub, nodes[nodes > hi]])
                guess = (win, v, a)
            stats["windows"] += 1
            if final:
                out_nodes.extend(win.tolist())
                out_v.extend(v.tolist())
                out_a.extend(a.tolist())
                break
            out_nodes.extend(win[:c].tolist())
            out_v.extend(v[:c].tolist())
            out_a.extend(a[:c].tolist())
            vs, as_ = float(v[c]), float(a[c])
            guess = (win[c:], v[c:], a[c:])
            start = int(win[c])
        return (np.array(out_v), np.array(out_a), np.array(out_nodes, dtype=int),
                self._finish(stats))

    def _overlap(self, prob: _Problem, win) -> float:
        """How far before a window's end its solution may be changed by the end's bound:
        overlap_factor times the stopping distance (jerk-limited) from the highest speed the
        plan can have in the window (win None: on the whole plan), plus min_overlap. The
        speed is the envelope's (an upper bound of the plan's), the node bound where a
        transition relaxes it."""
        cfg, lim = self.config, prob.lim
        idx = slice(None) if win is None else win
        v_top = float(np.max(prob.v_env[idx]))
        if prob.transition_end > 0:
            sel = np.arange(len(prob.s))[idx]
            sel = sel[sel <= prob.transition_end]
            if len(sel):
                v_top = max(v_top, float(np.max(prob.vmax[sel])))
        stop_dist = v_top ** 2 / (2 * -lim["a_lo"]) + v_top * (-lim["a_lo"]) / lim["jx"]
        return cfg.overlap_factor * stop_dist + cfg.min_overlap

    def _exceeded(self, prob: _Problem, win, v, a, c: int, final: bool) -> np.ndarray:
        """Samples (global mask) of win[0]..win[c] where the output, measured independently
        (check.measure), exceeds the OPM or the speed limit by more than refine_trigger."""
        N = len(prob.s) - 1
        bad = np.zeros(N + 1, bool)
        lo = int(win[0])
        hi = int(win[min(c + 1, len(win) - 1)]) if not final else int(win[-1])
        if hi - lo < 3:
            return bad
        seg = self._model(prob, win, v, a, lo, hi)
        m = check.measure(seg["s"], prob.geo["x"][lo:hi + 1], prob.geo["y"][lo:hi + 1],
                          seg["v"], seg["t"], steering=self.config.steering)
        opm = prob.opm
        k = 1.0 + self.config.refine_trigger
        ex = _outside(m, opm, k, seg["v"], prob.limit[lo:hi + 1])
        # one-sided differences at a cut are not a measurement: skip cut ends
        if lo > 0:
            ex[:2] = False
        if hi < N:
            ex[-2:] = False
        # a declared transition is exempt, and so are the two samples after its end: the
        # central differences there (j_x is a difference of a difference) still see the
        # transition's larger jerk, which no refinement can change (it only re-solved the
        # same plan, three times, after every change of OPM with a fallback)
        if prob.transition_end > 0:
            ex[: max(prob.transition_end - lo + 3, 0)] = False
        bad[lo:hi + 1] = ex
        return bad

    @staticmethod
    def _model(prob: _Problem, nodes, v_n, a_n, lo: int, hi: int) -> dict:
        """The NLP's profile (a_x linear in s on each segment) at samples lo..hi."""
        s = prob.s
        idx = np.arange(lo, hi + 1)
        k = np.clip(np.searchsorted(nodes, idx, side="right") - 1, 0, len(nodes) - 2)
        s_k = s[nodes[k]]
        h = s[nodes[k + 1]] - s_k
        sig = s[idx] - s_k
        da = a_n[k + 1] - a_n[k]
        b = v_n[k] ** 2 + 2 * a_n[k] * sig + da * sig ** 2 / h
        v = np.sqrt(np.maximum(b, 0.0))
        a = a_n[k] + da * sig / h
        at = np.searchsorted(idx, nodes[(nodes >= lo) & (nodes <= hi)])
        v[at] = v_n[(nodes >= lo) & (nodes <= hi)]
        a[at] = a_n[(nodes >= lo) & (nodes <= hi)]
        vs = v[1:] + v[:-1]
        with np.errstate(divide="ignore"):
            t = np.concatenate([[0.0], np.cumsum(2.0 * np.diff(s[idx]) / vs)])
        return {"s": s[idx], "v": v, "a": a, "t": t, "jx": v * da / h}

    @staticmethod
    def _finish(stats):
        st = stats["window_status"]
        stats["status"] = st[0] if len(set(st)) == 1 else ",".join(sorted(set(st)))
        return stats

    def _jy_points(self, prob: _Problem, win: np.ndarray):
        """The j_y rows of win: at its nodes 1..n the path's kappa, dkappa/ds and the j_y
        bound there; per NLP segment one point inside it (the steps' points, prob.jy_point;
        on a longer segment the one of steepest kappa'): its place (0..1 of the segment),
        kappa, dkappa/ds and the bound there. The bounds: the body frame's headroom
        (_body_jy) with the path's dkappa/ds at the row's own point, from the bound before
        it (interpolated between the samples) and the envelope's speed there."""
        node, pt = prob.jy_point
        s = prob.s
        lo, hi = win[:-1], win[1:]
        steps = lo.copy()
        for k in np.flatnonzero(hi - lo > 1):       # longer segments: their steepest step
            steps[k] = lo[k] + int(np.argmax(np.abs(pt[2, lo[k]:hi[k]])))
        f = pt[0, steps]

        def at(arr):
            return arr[steps] + f * (arr[steps + 1] - arr[steps])

        base, lim = prob.jy_base, prob.lim
        b_node = self._body_jy(base[hi], prob.v_env[hi], node[1, hi], lim)
        b_pt = self._body_jy(at(base), at(prob.v_env), pt[2, steps], lim)
        place = (s[steps] + f * (s[steps + 1] - s[steps]) - s[lo]) / (s[hi] - s[lo])
        return node[0, hi], node[1, hi], b_node, place, pt[1, steps], pt[2, steps], b_pt

    def _solve_window(self, prob: _Problem, win: np.ndarray, v_start: float, a_start: float,
                      end: str, stats: dict, guess) -> tuple[np.ndarray, np.ndarray]:
        n = len(win) - 1
        t0 = time.perf_counter()
        tpl: Template = self._cache.get(n)
        stats["build_time"] += time.perf_counter() - t0
        lim = prob.lim
        s = prob.s
        sn = s[win]
        h = np.diff(sn)
        kap = prob.kappa[win]
        # segment midpoints: curvature and the strictest speed limit inside the segment
        smid = 0.5 * (sn[1:] + sn[:-1])
        kmid = np.interp(smid, s, prob.kappa)
        lo_i, hi_i = win[:-1], win[1:]
        # the speed limit inside a segment (limits change only at nodes; the new value holds
        # from its node on, so the interior has the limit of the segment's first node)
        lim_inner = np.minimum(prob.limit[np.minimum(lo_i + 1, hi_i)], prob.limit[lo_i])
        m = 1 - self.config.margin
        ay_mid = np.minimum(prob.ay_arr[lo_i], prob.ay_arr[hi_i])
        vlat_mid = np.sqrt(ay_mid / np.maximum(np.abs(kmid), 1e-12))
        v_mid_bound = np.minimum(lim_inner * m, vlat_mid)
        # in a transition the relaxed envelope holds at the midpoint too
        in_trans_mid = smid <= s[prob.transition_end]
        v_mid_bound = np.where(in_trans_mid & (prob.transition_end > 0),
                               np.maximum(v_mid_bound, np.interp(smid, s, prob.vmax)),
                               v_mid_bound)
        w = 1.0 / np.maximum(v_mid_bound, 1e-3) ** 2
        st = self.config.steering
        car = ([st.wheelbase, st.understeer_gradient] if st is not None else [0.0, 0.0])
        # the j_y rows: at the nodes 1..n (the path's kappa, kappa' there) and at one point
        # inside each segment (where the path's kappa' is steepest, or the middle) with the
        # plan's own v^2, a_x there (quadratic, linear on the segment)
        jnk, jnd, jynb, jf, jk, jd, jyb_pt = self._jy_points(prob, win)
        p = np.concatenate([h, prob.kappa_pk[win], jnk, jnd, jf, jk, jd, w, prob.st_dk[win],
                            prob.st_c1[win[1:]], car])
        # node bounds: speed limit as the min over the adjacent segments' interiors
        vmax_n = prob.vmax[win].copy()
        left = np.concatenate([[np.inf], lim_inner])
        right = np.concatenate([lim_inner, [np.inf]])
        in_trans = (win <= prob.transition_end) & (prob.transition_end > 0)
        vmax_n = np.where(in_trans, vmax_n, np.minimum(vmax_n, np.minimum(left, right) * m))
        lv, uv = np.zeros(n + 1), vmax_n
        la, ua = prob.a_lo[win].copy(), prob.a_hi[win].copy()
        lv[0] = uv[0] = v_start
        la[0] = ua[0] = a_start
        if end == "stop":
            lv[n] = uv[n] = 0.0
            la[n] = ua[n] = 0.0
        elif end == "window":
            uv[n] = min(uv[n], max(prob.v_safe[win[-1]], 0.0))
        lbx, ubx = tpl.pack(lv, la), tpl.pack(uv, ua)
        jxb = np.maximum(prob.jx_arr[win[:-1]], prob.jx_arr[win[1:]])
        stb = prob.st_c0[win[1:]]
        lbg = tpl.pack_rows(eq=0.0, jx=-jxb, jy=-jyb_pt, jyn=-jynb, mid=-np.inf, sp=-np.inf,
                            sn=-stb)
        ubg = tpl.pack_rows(eq=0.0, jx=jxb, jy=jyb_pt, jyn=jynb, mid=1.0, sp=stb, sn=np.inf)
        # the start state to 1e-6: a window's start is the previous window's solution, which
        # a warm solve confirms only to IPOPT's tolerance (an a_x of 0.5988000087 on its bound
        # 0.5988 came back as 0.5988 and the next window of the next plan was solved cold);
        # the warm start is checked like any solve, so a start that close is safe
        wkey = (n, s[win].tobytes(), round(float(v_start), 6), round(float(a_start), 6), end)
        known = self._memory["windows"].get(wkey)
        res = None
        t0 = time.perf_counter()
        if known is not None:
            # the same window of the same route and OPM was solved in the last plan: start
            # from its primal-dual solution (IPOPT confirms it in a few iterations)
            warm = self._cache.warm(tpl)
            res = warm(x0=known[0], lam_x0=known[1], lam_g0=known[2], p=p, lbx=lbx,
                       ubx=ubx, lbg=lbg, ubg=ubg)
            st = warm.stats()
            stats["warm_iterations"] = (stats.get("warm_iterations", 0)
                                        + int(st.get("iter_count", 0)))
            x = np.asarray(res["x"]).ravel()
            infeasible = _violation(x, np.asarray(res["g"]).ravel(), lbx, ubx, lbg, ubg)
            if str(st.get("return_status")) in _OK_STATUS and infeasible <= 1e-3:
                stats["warm"] = stats.get("warm", 0) + 1
            else:
                res = None      # not confirmed: solve it cold
        if res is None:
            x0 = tpl.pack(*self._guess(prob, win, v_start, a_start, end, guess, (lv, la),
                                       (uv, ua)))
            res = tpl.solver(x0=x0, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
            st = tpl.solver.stats()
            x = np.asarray(res["x"]).ravel()
            infeasible = None
        stats["nlp_time"] += time.perf_counter() - t0
        status = str(st.get("return_status", "unknown"))
        stats["iterations"] += int(st.get("iter_count", 0))
        stats["solves"] = stats.get("solves", 0) + 1
        stats["window_status"].append(status)
        if status not in _OK_STATUS or not np.all(np.isfinite(x)):
            raise PlanningError(f"the velocity NLP failed ({status}) on the window "
                                f"{s[win[0]]:.0f}-{s[win[-1]]:.0f} m; the limits may be "
                                f"impossible to meet from this state", "solver")
        # independent feasibility of the raw solution (IPOPT's own tolerance is scaled)
        if infeasible is None:
            infeasible = _violation(x, np.asarray(res["g"]).ravel(), lbx, ubx, lbg, ubg)
        if infeasible > 1e-3:
            raise PlanningError(f"the velocity NLP returned an infeasible point (violation "
                                f"{infeasible:.2g}) on "
                                f"{s[win[0]]:.0f}-{s[win[-1]]:.0f} m", "solver")
        # kept as casadi's own matrices: the warm start takes them back as they are (a
        # conversion to numpy and back costs ~0.1 ms a vector)
        self._collect[wkey] = (res["x"], res["lam_x"], res["lam_g"])
        v = np.clip(tpl.v(x), 0.0, None)
        v[0] = v_start
        a = tpl.a(x).copy()
        a[0] = a_start
        return v, a

    def _guess(self, prob, win, v_start, a_start, end, guess, lower, upper):
        n = len(win) - 1
        sn = prob.s[win]
        vmax_n = upper[0]
        v_end = 0.0 if end == "stop" else None
        lim = prob.lim
        vg = forward_backward(sn - sn[0], np.maximum(vmax_n, 0.0), 0.5 * lim["a_hi"],
                              0.5 * lim["a_lo"], v_start, v_end)
        if end == "window":
            vg = np.minimum(vg, np.maximum(prob.v_safe[win], 0.0))
        if guess is not None:
            gi, gv, ga = guess
            vg_prev = np.interp(sn, prob.s[gi], gv, right=np.nan)
            use = np.isfinite(vg_prev) & (sn <= prob.s[gi[-1]])
            vg = np.where(use, vg_prev, vg)
        vg = np.clip(vg, 0.0, np.maximum(vmax_n, 0.0))
        vg[1:-1] = np.maximum(vg[1:-1], np.minimum(0.3, 0.5 * vmax_n[1:-1]))
        vg[0] = v_start
        b = vg ** 2
        ag = np.gradient(b, sn) / 2.0 if n >= 2 else np.zeros(n + 1)
        if guess is not None:
            ga_i = np.interp(sn, prob.s[gi], ga, right=np.nan)
            ag = np.where(np.isfinite(ga_i) & (sn <= prob.s[gi[-1]]), ga_i, ag)
        ag = np.clip(ag, lower[1], upper[1])
        ag[0] = a_start
        if end == "stop":
            vg[-1] = 0.0
            ag[-1] = 0.0
        return vg, ag

    # -- output -------------------------------------------------------------------------------
    def _output(self, prob: _Problem, nodes, v_n, a_n, opm, end, v0, a0) -> Profile:
        s = prob.s
        seg = self._model(prob, nodes, v_n, a_n, 0, len(s) - 1)
        v, a, t, jx = seg["v"], seg["a"], seg["t"], seg["jx"]
        if np.any(v[1:] + v[:-1] <= 0):
            raise PlanningError("the plan stands still before its end (zero speed on a step)",
                                "solver")
        kap = prob.kappa
        ay = v * v * kap
        # lateral jerk as measured: d(a_y)/dt by finite differences over the output
        jy = np.gradient(ay, t)
        cols = (s, prob.geo["x"], prob.geo["y"], prob.geo["heading"], kap, v, a, ay, jx, jy, t)
        if not all(np.all(np.isfinite(c)) for c in cols):
            raise PlanningError("the plan contains non-finite values", "solver")
        prof = Profile(s=s.copy(), x=prob.geo["x"].copy(), y=prob.geo["y"].copy(),
                       heading=prob.geo["heading"].copy(), curvature=kap.copy(), v=v, a_x=a,
                       a_y=ay, j_x=jx, j_y=jy, t=t, opm=opm, speed_limit=prob.limit.copy(),
                       started_outside=bool(prob.outside), outside_reasons=prob.outside,
                       end=end, v0=v0, a0=a0, steering=self.config.steering)
        prof.inside_from_s = float(s[0])
        if prob.outside or prob.transition_end:
            prof.inside_from_s = self._inside_from(prof, opm)
        return prof

    def _inside_from(self, prof: Profile, opm: OPM) -> float:
        """First s after which the profile, measured independently, stays inside the OPM
        and the speed limit (to within refine_trigger)."""
        m = check.measure(prof.s, prof.x, prof.y, prof.v, prof.t, steering=prof.steering)
        bad = _outside(m, opm, 1 + self.config.refine_trigger, prof.v, prof.speed_limit)
        if not bad.any():
            return float(prof.s[0])
        last = int(np.flatnonzero(bad)[-1])
        return float(prof.s[min(last + 1, len(prof.s) - 1)])

    def _verify(self, prof: Profile, opm: OPM) -> None:
        tol = self.config.verify_tolerance_pct
        viol = prof.violations(opm)
        bad = {k: v for k, v in viol.items() if k != "t_consistency" and v > tol}
        if bad:
            worst = max(bad, key=bad.get)
            raise PlanningError(f"the planned profile exceeds {worst} by {bad[worst]:.2f} % "
                                f"when re-measured (tolerance {tol} %); not returning it",
                                "solver")
        prof.info["violations_pct"] = viol


def node_planner_config(**overrides) -> PlannerConfig:
    """The PlannerConfig the planner node plans with, for plans made in-process (benches,
    tests): config/params.yaml's jerk_margin, stop_decel_fraction and the car's steering limits, then
    ``overrides`` (e.g. v_max)."""
    from .vehicle_limits import planner_parameters, steering_limits
    node = planner_parameters()
    return PlannerConfig(**{"jerk_margin": float(node["jerk_margin"]),
                            "stop_decel_fraction": float(node["stop_decel_fraction"]),
                            "steering": steering_limits(planner=node), **overrides})
