"""Helpers of the velocity planner that need no solver: the speed envelope (forward-backward
pass) and the placement of the NLP nodes on the output grid.

Pure numpy.
"""
from __future__ import annotations

import heapq

import numpy as np


def forward_backward(s: np.ndarray, vmax: np.ndarray, a_acc: float, a_dec: float,
                     v_start: float | None, v_end: float | None) -> np.ndarray:
    """Largest speed profile with v <= vmax, v dv/ds <= a_acc and >= a_dec (a_dec < 0),
    starting at v_start (None: free) and ending at v_end (None: free). Vectorised: the
    forward recursion b_{i+1} = min(vmax^2, b_i + 2 a ds) is a running minimum."""
    b = np.square(vmax)
    if v_start is not None:
        b = b.copy()
        b[0] = min(b[0], v_start ** 2) if v_start <= vmax[0] else v_start ** 2
    fwd = 2.0 * a_acc * s + np.minimum.accumulate(b - 2.0 * a_acc * s)
    b = np.minimum(b, fwd)
    if v_end is not None:
        b[-1] = min(b[-1], v_end ** 2)
    r = s[-1] - s
    bwd = (-2.0 * a_dec) * r + np.minimum.accumulate((b - (-2.0 * a_dec) * r)[::-1])[::-1]
    b = np.minimum(b, bwd)
    return np.sqrt(np.maximum(b, 0.0))


def _interp_error(f: np.ndarray, span: int) -> np.ndarray:
    """For every start p: max_{p<i<p+span} |f_i - linear interpolation of f_p, f_{p+span}|.
    Length len(f) - span (spans that fit)."""
    n = len(f)
    if span <= 1 or n <= span:
        return np.zeros(max(n - span, 0))
    win = np.lib.stride_tricks.sliding_window_view(f, span + 1)
    frac = np.arange(span + 1) / span
    lin = win[:, :1] + (win[:, -1:] - win[:, :1]) * frac
    return np.max(np.abs(win - lin), axis=1)


def _window_min(tol: np.ndarray, span: int) -> np.ndarray:
    """min of tol over every window of span + 1 samples."""
    win = np.lib.stride_tricks.sliding_window_view(tol, span + 1)
    return win.min(axis=1)


def place_nodes(kappa: np.ndarray, dkappa: np.ndarray, v_env: np.ndarray, limit: np.ndarray,
                a_y: float, j_y: float, a_abs: float, a_ref: float, spacing: float,
                h_max: float, accuracy: float, fine_until: int = 0, ay_span: float = 8.0,
                rest_grading: float = 0.3, force: np.ndarray | None = None,
                a_weight: float = 1.0, j_x: float | None = None, bulge_tol: float = 0.004,
                v_rest: float = 3.0, kappa_peak: np.ndarray | None = None,
                h_cap: np.ndarray | None = None) -> np.ndarray:
    """Indices (into the output samples) of the NLP nodes, first and last included.

    v_env is an upper bound of the speed (forward-backward pass). From it, upper bounds of
    the lateral acceleration A = v_env^2 |kappa| and lateral jerk
    J = v_env (2 a_abs |kappa| + v_env^2 |kappa'|) follow at every sample. A segment may span
    several samples only where that costs no accuracy:

    - where J could reach the j_y limit, segments are one sample (the NLP's j_y row is then
      exactly the finite difference one measures on the output);
    - where A could reach the a_y limit, at most ``ay_span`` m, and the curvature must be
      linear over the segment to within ``accuracy * a_y / v_env^2``;
    - near standstill (v_env < v_rest, where v^2 changes fast relative to itself) at most
      ``rest_grading * v_env^2 / (2 a_ref)``;
    - where the speed may be at its limit (v_env >= 0.97 limit), at most
      ``sqrt(16 bulge_tol v^3 / j_x)``: v^2 is quadratic on a segment and only its ends and
      middle are constrained, so it may bulge between them by up to j_x h^2 / (16 v) (with
      |da| <= j_x h / v); this keeps the bulge below bulge_tol of v^2;
    - the speed limit must not change inside a segment;
    - never longer than h_max; one sample per node up to ``fine_until`` (a transition)
      and where ``force`` is set.

    - at most ``h_cap`` m (per sample; e.g. ramp_cap: where a_x must change);
    ``a_weight`` scales a_abs in J (1: a strict bound; less: an estimate, with the planner's
    check-and-refine catching what it misses). ``kappa_peak`` (default kappa): the largest
    |kappa| of the path near each sample, for A and J; dkappa likewise the steepest.
    """
    n = len(kappa)
    if n < 2:
        raise ValueError("place_nodes: need at least two samples")
    max_span = max(1, int(np.floor(h_max / spacing + 1e-9)))
    spans = sorted({m for m in (32, 24, 16, 12, 8, 6, 4, 3, 2) if m <= max_span}
                   | ({max_span} if max_span > 1 else set()), reverse=True)
    ve = np.maximum(v_env, 0.05)
    slack = 1.0 - 5.0 * accuracy
    kp = np.abs(kappa if kappa_peak is None else kappa_peak)
    A = ve ** 2 * kp
    J = ve * (2.0 * a_weight * a_abs * kp + ve ** 2 * np.abs(dkappa))
    jzone = (J > slack * j_y).astype(float)
    azone = (A > slack * a_y).astype(float)
    tol_k = np.where(azone > 0, accuracy * a_y / ve ** 2, np.inf)
    cap = np.full(n, float(max_span))
    rest = ve < v_rest
    cap[rest] = np.maximum(1.0, rest_grading * ve[rest] ** 2 / (2.0 * a_ref) / spacing)
    if j_x is not None:
        near = ve >= 0.97 * limit
        cap[near] = np.minimum(cap[near], np.maximum(
            1.0, np.sqrt(16.0 * bulge_tol * ve[near] ** 3 / j_x) / spacing))
    if h_cap is not None:
        cap = np.minimum(cap, np.maximum(1.0, h_cap / spacing))
    cap[: max(fine_until, 0) + 1] = 1.0
    cap = np.where(jzone > 0, 1.0, cap)
    if force is not None:
        cap = np.where(force, 1.0, cap)
    cap = np.where(azone > 0, np.minimum(cap, max(1.0, ay_span / spacing)), cap)
    cap = np.floor(cap + 1e-9).astype(int)
    lim_change = np.zeros(n, bool)
    lim_change[1:] = limit[1:] != limit[:-1]
    cum = np.concatenate([[0], np.cumsum(lim_change)])
    # best[p]: the longest admissible span from sample p (1 if none); the grid then steps
    # greedily from 0. A span is admissible where every sample's cap allows it (no sample of
    # cap < m inside: counted with a cumulative sum), the speed limit does not change inside,
    # and, where the a_y zone reaches into it, the curvature is linear within tolerance.
    best = np.ones(n, dtype=int)
    finite_tol = np.isfinite(tol_k)
    any_tol = bool(finite_tol.any())
    for m in sorted(spans):
        if n <= m:
            continue
        short = np.concatenate([[0], np.cumsum(cap < m)])
        good = (short[m + 1:] - short[:n - m]) == 0
        if lim_change.any():
            good &= (cum[m:n] - cum[1:n - m + 1]) == 0
        if any_tol and m > 1:
            ft = np.concatenate([[0], np.cumsum(finite_tol)])
            idx = np.flatnonzero(good & ((ft[m + 1:] - ft[:n - m]) > 0))
            if len(idx):
                win = idx[:, None] + np.arange(m + 1)
                f = kappa[win]
                frac = np.arange(m + 1) / m
                lin = f[:, :1] + (f[:, -1:] - f[:, :1]) * frac
                err = np.max(np.abs(f - lin), axis=1)
                good[idx] = err <= tol_k[win].min(axis=1)
        best[: n - m][good] = m
    steps = best.tolist()
    nodes = [0]
    p = 0
    while p < n - 1:
        p += steps[p]
        nodes.append(p)
    return np.array(nodes, dtype=int)


def ramp_cap(s: np.ndarray, v_env: np.ndarray, a_lo: float, a_hi: float, j_x: float,
             parts: int) -> np.ndarray:
    """Longest NLP segment (m) at each sample so that a jerk-limited change of a_x can be
    followed: a_x is linear on a segment, so where the optimum turns from accelerating to
    braking (or to cruising, or out of a curve's bound) at the j_x limit, a segment spanning
    that turn cuts it short (the plan is slower). The speed envelope v_env shows where:
    its a_x = d(v_env^2)/ds / 2 kinks there. A full swing a_hi -> a_lo at the jerk limit takes
    ell = v (a_hi - a_lo) / j_x m; wherever a_env changes by more than (a_hi - a_lo) / parts
    within +-ell of a sample, segments there are at most ell / parts (inf elsewhere)."""
    n = len(s)
    cap = np.full(n, np.inf)
    if parts <= 0 or n < 3:
        return cap
    span = a_hi - a_lo
    a_env = 0.5 * np.diff(np.square(v_env)) / np.maximum(np.diff(s), 1e-9)
    a_s = np.concatenate([a_env, a_env[-1:], a_env[-1:]])   # sample i: step i (+ a pad)
    ell = np.maximum(v_env, 0.0) * span / j_x
    lo = np.searchsorted(s, s - ell, side="left")
    hi = np.minimum(np.searchsorted(s, s + ell, side="right"), n)
    hi = np.maximum(hi, lo + 1)
    idx = np.empty(2 * n, dtype=int)
    idx[0::2], idx[1::2] = lo, hi
    rng = (np.maximum.reduceat(a_s, idx)[0::2] - np.minimum.reduceat(a_s, idx)[0::2])
    zone = rng > span / parts
    cap[zone] = ell[zone] / parts
    return cap


def refine_to(nodes: np.ndarray, count: int) -> np.ndarray:
    """Split the longest segments (at their middle sample) until there are ``count``
    segments (no-op if there are already that many). Segments of one sample cannot split."""
    nodes = np.asarray(nodes, dtype=int)
    need = count - (len(nodes) - 1)
    if need <= 0:
        return nodes
    heap = [(-(int(b) - int(a)), int(a), int(b)) for a, b in zip(nodes[:-1], nodes[1:])]
    heapq.heapify(heap)
    new = []
    while need > 0 and heap:
        neg, a, b = heapq.heappop(heap)
        if -neg < 2:
            heapq.heappush(heap, (neg, a, b))
            break
        m = (a + b) // 2
        new.append(m)
        heapq.heappush(heap, (-(m - a), a, m))
        heapq.heappush(heap, (-(b - m), m, b))
        need -= 1
    return np.array(sorted(set(nodes.tolist()) | set(new)), dtype=int)
