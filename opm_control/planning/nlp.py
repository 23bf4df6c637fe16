"""The velocity NLP: a simultaneous, discretised minimum-time problem along the path, built
with casadi once per size and solved by IPOPT (docs/planner.md, "Formulation").

Nodes k = 0..n at arc lengths s_k (segment lengths h_k, non-uniform). Decision variables:
speed v_k and longitudinal acceleration a_k at the nodes. Inside a segment a_x is linear in
s, so v^2 is exactly quadratic in s (d(v^2)/ds = 2 a_x):

    kinematics   v_{k+1}^2 - v_k^2 = h_k (a_k + a_{k+1})                  (equality)
    a_x          a_min_k <= a_k <= a_max_k                                (bounds)
    speed, a_y   0 <= v_k <= v_max_k = min(limit, sqrt(a_y / |kappa_k|))  (bounds)
    mid-segment  v^2(h_k / 2) * w_k <= 1,  w_k = max(|kappa_mid| / a_y, 1 / limit^2)
    j_x          |a_{k+1} - a_k| / h_k * max v on the segment <= j_x    (j_x = v da_x/ds)
    j_y          |v (2 a kappa + v^2 kappa')| <= j_y at the nodes 1..n (kappa, kappa' the
                 path's there) and at one point p inside each segment (place f_k in
                 0..1: where the path's kappa' is steepest, else the middle; kappa_p,
                 kappa'_p the path's there) with the plan's own a_p = a_k + f_k da_k,
                 v_p^2 = v_k^2 + h_k f_k (2 a_k + f_k da_k), da_k = a_{k+1} - a_k
    steering     |r_k| <= c0_k + c1_k v_k, r_k = v_k (L + K v_k^2) kappa'_k + 2 K v_k kappa_k a_k
                 (nodes 1..n: the steady-state steering rate, L wheelbase, K understeer
                 gradient; c0 + c1 v a line below the car's rate limit over speed; two rows,
                 r - c1 v <= c0 and r + c1 v >= -c0; +-inf: no row)
    objective    sum_k 2 h_k / (v_k + v_{k+1})                            (travel time)

Everything route-, OPM-, car- and state-dependent enters as parameters (h, kappa, the j_y
rows' kappa, kappa' and f, w, kappa', L, K) or as bounds, so one built solver serves every
route and preference of that size.

No rclpy; casadi only.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

#: smoothing of max(v_k, v_{k+1}) in the j_x row (m/s)
SMOOTH_MAX_EPS = 1e-4
INTERLEAVE = True
#: the constraint rows per segment k, in this order (jyn: j_y at node k + 1; sp, sn: the
#: steering rate at node k + 1)
ROW_KINDS = ("eq", "jx", "jy", "jyn", "mid", "sp", "sn")


#: smoothing of the max of two v^2 (>= 0) in the j_x row: relative, plus an absolute floor
#: (m^2/s^2). An absolute 1e-2 alone made the row see v >= 0.12 m/s near rest and cost a
#: start from rest ~0.5 s.
SMOOTH_MAX_REL = 1e-4
SMOOTH_MAX_ABS = 1e-8


def _smooth_max(x, y):
    """max(x, y) + at most eps, smooth; eps = SMOOTH_MAX_REL (x + y) + SMOOTH_MAX_ABS
    (x, y >= 0)."""
    d = 0.5 * (x - y)
    eps = SMOOTH_MAX_REL * (x + y) + SMOOTH_MAX_ABS
    return 0.5 * (x + y) + ca.sqrt(d * d + eps * eps)


#: IPOPT options of the warm-start solver (on top of the planner's)
WARM_OPTIONS = {"warm_start_init_point": "yes", "mu_init": 1e-6, "max_iter": 40,
                "warm_start_bound_push": 1e-8, "warm_start_bound_frac": 1e-8,
                "warm_start_slack_bound_push": 1e-8, "warm_start_slack_bound_frac": 1e-8,
                "warm_start_mult_bound_push": 1e-8}


@dataclass
class Template:
    """A built solver for n segments and the index layout of its variables and rows;
    ``warm``: the same NLP started from a given primal-dual point (x0, lam_x0, lam_g0), built
    by TemplateCache.warm() when first needed."""
    n: int
    solver: ca.Function
    options: dict | None = None
    warm: ca.Function | None = None

    # variable layout: v_0, a_0, v_1, a_1, ... (interleaved: a banded KKT system)
    def v(self, x: np.ndarray) -> np.ndarray:
        return x[0::2] if INTERLEAVE else x[: self.n + 1]

    def a(self, x: np.ndarray) -> np.ndarray:
        return x[1::2] if INTERLEAVE else x[self.n + 1:]

    def pack(self, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        if INTERLEAVE:
            x = np.empty(2 * (self.n + 1))
            x[0::2], x[1::2] = v, a
            return x
        return np.concatenate([v, a])

    def pack_rows(self, **rows: np.ndarray) -> np.ndarray:
        """Row vector (lbg/ubg) from per-kind arrays eq, jx, jy, mid (each length n: per
        segment), jyn (j_y at nodes 1..n) and sp, sn (length n: the steering rate at nodes
        1..n, r - c1 v and r + c1 v)."""
        order = ROW_KINDS
        if INTERLEAVE:
            out = np.empty((self.n, len(order)))
            for j, k in enumerate(order):
                out[:, j] = rows[k]
            return out.ravel()
        return np.concatenate([np.broadcast_to(rows[k], (self.n,)) for k in order])

    @property
    def n_rows(self) -> int:
        return len(ROW_KINDS) * self.n


def build(n: int, ipopt_options: dict) -> Template:
    """Build (casadi SX, expanded) the NLP with n segments."""
    v = ca.SX.sym("v", n + 1)
    a = ca.SX.sym("a", n + 1)
    h = ca.SX.sym("h", n)
    kap = ca.SX.sym("kappa", n + 1)
    jnk = ca.SX.sym("jy_node_kappa", n)    # the path's kappa, kappa' at nodes 1..n
    jnd = ca.SX.sym("jy_node_dkappa", n)
    jf = ca.SX.sym("jy_place", n)      # the j_y row's point: its place on the segment (0..1),
    jk = ca.SX.sym("jy_kappa", n)      # the path's curvature and dkappa/ds there
    jd = ca.SX.sym("jy_dkappa", n)
    w = ca.SX.sym("w", n)
    dkap = ca.SX.sym("dkappa", n + 1)
    c1 = ca.SX.sym("c1", n)            # slope of the steering-rate limit's line (nodes 1..n)
    car = ca.SX.sym("car", 2)          # wheelbase L (m), understeer gradient K (rad s^2/m)
    b = v * v
    da = a[1:] - a[:-1]
    eq = b[1:] - b[:-1] - h * (a[:-1] + a[1:])
    bmid = 0.5 * (b[:-1] + b[1:]) - 0.25 * da * h
    # j_x = v da/ds is largest where v is: the larger end, or inside if v peaks there
    bmx = _smooth_max(_smooth_max(b[:-1], b[1:]), bmid)
    jx = da / h * ca.sqrt(bmx + SMOOTH_MAX_EPS ** 2)
    # j_y = d(a_y)/dt = v (2 a_x kappa + v^2 kappa') at one point of each segment (place jf,
    # the path's kappa jk, kappa' jd there) with the plan's own a_x (linear on the segment)
    # and v^2 there (quadratic: v^2(sigma) = v_k^2 + 2 a_k sigma + (a_k+1 - a_k) sigma^2 / h)
    ap = a[:-1] + jf * da
    bp = b[:-1] + h * jf * (2.0 * a[:-1] + jf * da)
    vp = ca.sqrt(_smooth_max(bp, 0.0) + SMOOTH_MAX_EPS ** 2)
    jy = vp * (2.0 * ap * jk + bp * jd)
    # and at the nodes 1..n (node 0 is the fixed start state)
    jyn = v[1:] * (2.0 * a[1:] * jnk + b[1:] * jnd)
    mid = bmid * w
    # steady-state steering rate d(delta)/dt, delta = (L + K v^2) kappa (node 0 is the fixed
    # start state: no row)
    v1, a1 = v[1:], a[1:]
    st = v1 * (car[0] + car[1] * b[1:]) * dkap[1:] + 2.0 * car[1] * v1 * kap[1:] * a1
    sp = st - c1 * v1
    sn = st + c1 * v1
    f = ca.sum1(2.0 * h / (v[:-1] + v[1:] + 1e-9))
    if INTERLEAVE:
        X = ca.reshape(ca.horzcat(v, a).T, -1, 1)
        G = ca.reshape(ca.horzcat(eq, jx, jy, jyn, mid, sp, sn).T, -1, 1)
    else:
        X = ca.vertcat(v, a)
        G = ca.vertcat(eq, jx, jy, jyn, mid, sp, sn)
    nlp = {"x": X, "p": ca.vertcat(h, kap, jnk, jnd, jf, jk, jd, w, dkap, c1, car), "f": f, "g": G}
    opts = {"print_time": False, "error_on_fail": False, "verbose_init": False}
    opts.update({f"ipopt.{k}": val for k, val in ipopt_options.items()})
    solver = ca.nlpsol(f"opm_velocity_{n}", "ipopt", nlp, opts)
    return Template(n=n, solver=solver, options=dict(ipopt_options))


def build_warm(tpl: Template) -> ca.Function:
    """The same NLP for a warm start from a known primal-dual point (a replan of the same
    route and OPM): IPOPT starts at that point with a small barrier parameter. It reuses the
    built solver's derivative functions, so it costs a third of the build; built when first
    needed."""
    solver = tpl.solver
    wopts = {"print_time": False, "error_on_fail": False, "verbose_init": False,
             "hess_lag": solver.get_function("nlp_hess_l"),
             "jac_g": solver.get_function("nlp_jac_g"),
             "grad_f": solver.get_function("nlp_grad_f")}
    wopts.update({f"ipopt.{k}": val for k, val in tpl.options.items()})
    wopts.update({f"ipopt.{k}": val for k, val in WARM_OPTIONS.items()})
    return ca.nlpsol(f"opm_velocity_warm_{tpl.n}", "ipopt", solver.oracle(), wopts)


class TemplateCache:
    """Built solvers by size; building takes 20-300 ms of CPU, so each size is built once.
    ``built_s``: wall time spent building so far (s)."""

    def __init__(self, ipopt_options: dict):
        self._options = dict(ipopt_options)
        self._templates: dict[int, Template] = {}
        self._lock = threading.Lock()
        self.built_s = 0.0

    def get(self, n: int) -> Template:
        with self._lock:
            t = self._templates.get(n)
            if t is None:
                t0 = time.perf_counter()
                t = build(n, self._options)
                self._templates[n] = t
                self.built_s += time.perf_counter() - t0
            return t

    def warm(self, tpl: Template) -> ca.Function:
        """tpl's warm-start solver (built on first use; counted in built_s)."""
        with self._lock:
            if tpl.warm is None:
                t0 = time.perf_counter()
                tpl.warm = build_warm(tpl)
                self.built_s += time.perf_counter() - t0
            return tpl.warm

    def sizes(self) -> list[int]:
        return sorted(self._templates)
