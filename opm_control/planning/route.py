"""Routes: reading a polyline (CSV), cleaning it, and smoothing it into a drivable,
curvature-continuous reference within a set distance of the polyline (docs/planner.md,
"Smoothing").

Smoothing, in short: the cleaned polyline is resampled every ``resample`` m along its length
and smoothed by a weighted Whittaker-Henderson smoother with a third-difference penalty
(minimises  sum w_i |q_i - p_i|^2 + lam sum |Delta^3 q_i|^2,  i.e. the change of curvature,
solved as one sparse linear system for x and y). Where a smoothed point ends up farther than
``target`` from the polyline its weight is raised (iteratively reweighted) until every point
is inside; the result is fitted with a quintic spline (C4: curvature and its derivative are
continuous), resampled at uniform arc length, and the distance to the polyline checked again.

Pure numpy/scipy; no rclpy.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from scipy import sparse
from scipy.interpolate import make_interp_spline
from scipy.sparse.linalg import splu

from .check import menger_curvature
from .corners import corner_stretches, design_turn
from .errors import PlanningError

#: points closer than this (m) to the previous one are duplicates and dropped
DUPLICATE_TOL = 0.05
#: corners are rounded to this multiple of the car's smallest radius (headroom for the final
#: smoothing), and the radius grows by CORNER_RADIUS_STEP while the result is still too tight
CORNER_RADIUS_FACTOR = 1.03
CORNER_RADIUS_STEP = 1.01
CORNER_ATTEMPTS = 5
#: length (m) of the chords that give a corner's entry and exit directions
CORNER_LEG = 5.0
#: a turn may begin (end) this far (m) before (after) an open route's start (end): the route
#: then starts on the turn, within the deviation bound of the polyline's first point
CORNER_END_SLACK = 0.4
#: the light smoothing after rounding keeps within this of the rounded polyline (m)
CORNER_JOIN_DEVIATION = 0.1
#: and this smoothing length (m): it blends the joins, and shortens the turn's ramps little
CORNER_SMOOTHING_LENGTH = 5.0
#: a corner's report window reaches this far (m of polyline) beyond its turn on either side
CORNER_WINDOW = 5.0
#: weight of the points in a relaxed window (the others: 1), its first half-width (m) and
#: growth while the curvature there is still beyond the car's
RELAX_WEIGHT = 1e-6
RELAX_HALF_WIDTH = 6.0
RELAX_GROWTH = 1.5
#: spacing (m) of the dense samples the two-sided deviation is measured on
DEVIATION_STEP = 0.25
#: the continuous curvature (Route.curvature_fine) is tabulated this many times per sample
#: spacing, from the arc-length splines' derivatives
FINE_PER_SAMPLE = 8


# -- reading --------------------------------------------------------------------------------
def load_route_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """x, y (m) and the optional third column speed_limit (m/s) of a route CSV. Lines starting
    with '#' and blank lines are ignored; a first line that is not numeric is taken as a
    header. Raises PlanningError with the line number on bad content."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise PlanningError(f"cannot read route file {path}: {exc.strerror or exc}",
                            "route") from exc
    rows: list[list[float]] = []
    ncol = None
    first_data = True
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = [p.strip() for p in line.replace(";", ",").split(",")]
        try:
            vals = [float(p) for p in parts]
        except ValueError:
            if first_data:
                first_data = False
                continue  # header line
            raise PlanningError(f"{path}:{lineno}: not numbers: {line!r}", "route") from None
        first_data = False
        if len(vals) not in (2, 3):
            raise PlanningError(f"{path}:{lineno}: expected 2 or 3 columns (x, y[, speed_limit]), "
                                f"got {len(vals)}", "route")
        if ncol is None:
            ncol = len(vals)
        elif len(vals) != ncol:
            raise PlanningError(f"{path}:{lineno}: {len(vals)} columns, earlier lines have {ncol}",
                                "route")
        rows.append(vals)
    if not rows:
        raise PlanningError(f"{path}: no route points", "route")
    arr = np.array(rows, dtype=float)
    lim = arr[:, 2] if arr.shape[1] == 3 else None
    return arr[:, 0], arr[:, 1], lim


# -- cleaning -------------------------------------------------------------------------------
def clean_polyline(x, y, speed_limit=None, closed: bool = False,
                   duplicate_tol: float = DUPLICATE_TOL):
    """Validated float arrays with consecutive duplicates dropped (and, if closed, a last
    point repeating the first). Raises PlanningError for NaN/inf, too few points, zero
    length, or bad speed limits."""
    try:
        x = np.asarray(x, dtype=float).ravel()
        y = np.asarray(y, dtype=float).ravel()
    except (TypeError, ValueError) as exc:
        raise PlanningError(f"route: x and y must be numbers ({exc})", "route") from None
    if x.shape != y.shape:
        raise PlanningError(f"route: x and y differ in length ({len(x)} and {len(y)})", "route")
    if len(x) < 2:
        raise PlanningError(f"route: need at least 2 points, got {len(x)}", "route")
    bad = ~(np.isfinite(x) & np.isfinite(y))
    if bad.any():
        raise PlanningError(f"route: point {int(np.flatnonzero(bad)[0])} is not finite "
                            f"(NaN or inf); {int(bad.sum())} such point(s)", "route")
    if speed_limit is not None:
        speed_limit = np.asarray(speed_limit, dtype=float).ravel()
        if speed_limit.shape != x.shape:
            raise PlanningError(f"route: speed_limit has {len(speed_limit)} values for "
                                f"{len(x)} points", "route")
        badl = ~np.isfinite(speed_limit) | (speed_limit <= 0)
        if badl.any():
            i = int(np.flatnonzero(badl)[0])
            raise PlanningError(f"route: speed_limit at point {i} must be a positive number, "
                                f"got {speed_limit[i]}", "route")
    keep = np.ones(len(x), bool)
    last = 0
    for i in range(1, len(x)):
        if math.hypot(x[i] - x[last], y[i] - y[last]) < duplicate_tol:
            keep[i] = False
        else:
            last = i
    x, y = x[keep], y[keep]
    if speed_limit is not None:
        speed_limit = speed_limit[keep]
    if closed and len(x) > 2 and math.hypot(x[-1] - x[0], y[-1] - y[0]) < duplicate_tol:
        x, y = x[:-1], y[:-1]
        if speed_limit is not None:
            speed_limit = speed_limit[:-1]
    if len(x) < (3 if closed else 2):
        raise PlanningError(f"route: {len(x)} distinct point(s) after dropping duplicates; "
                            f"need at least {3 if closed else 2}", "route")
    seg = np.hypot(np.diff(x), np.diff(y))
    length = float(seg.sum()) + (math.hypot(x[0] - x[-1], y[0] - y[-1]) if closed else 0.0)
    if not length > 1.0:
        raise PlanningError(f"route: length {length:.3g} m is too short to plan on (zero length?)",
                            "route")
    return x, y, speed_limit


# -- distance to a polyline -----------------------------------------------------------------
class _Polyline:
    """Distance queries to a polyline, restricted to the part within ``reach`` m of arc
    length of a hint (so a point is measured against the stretch of road it belongs to)."""

    def __init__(self, x: np.ndarray, y: np.ndarray, closed: bool):
        if closed:
            x = np.append(x, x[0])
            y = np.append(y, y[0])
        self.x, self.y = x, y
        self.sig = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))])
        self.length = float(self.sig[-1])
        self.closed = closed

    def point_at(self, sig: np.ndarray):
        """Points at arc lengths sig (wrapped for closed) and the segment index of each."""
        if self.closed:
            sig = np.mod(sig, self.length)
        sig = np.clip(sig, 0.0, self.length)
        seg = np.clip(np.searchsorted(self.sig, sig, side="right") - 1, 0, len(self.x) - 2)
        u = (sig - self.sig[seg]) / np.maximum(self.sig[seg + 1] - self.sig[seg], 1e-12)
        px = self.x[seg] + u * (self.x[seg + 1] - self.x[seg])
        py = self.y[seg] + u * (self.y[seg + 1] - self.y[seg])
        return px, py, seg

    def distance(self, qx: np.ndarray, qy: np.ndarray, hint: np.ndarray, reach: float):
        """min distance from each (qx, qy) to the segments within +-reach m of hint."""
        nseg = len(self.x) - 1
        if self.closed:
            hint = np.mod(hint, self.length)
        lo = np.searchsorted(self.sig, hint - reach, side="right") - 1
        hi = np.searchsorted(self.sig, hint + reach, side="left")
        if not self.closed:
            lo = np.clip(lo, 0, nseg - 1)
            hi = np.clip(hi, 0, nseg - 1)
        width = int(np.max(hi - lo)) + 1
        best = np.full(len(qx), np.inf)
        for off in range(width):
            seg = lo + off
            valid = seg <= hi
            if self.closed:
                seg = np.mod(seg, nseg)
            else:
                seg = np.clip(seg, 0, nseg - 1)
            ax, ay = self.x[seg], self.y[seg]
            bx, by = self.x[seg + 1], self.y[seg + 1]
            dx, dy = bx - ax, by - ay
            ll = dx * dx + dy * dy
            u = np.clip(((qx - ax) * dx + (qy - ay) * dy) / np.maximum(ll, 1e-18), 0.0, 1.0)
            d = np.hypot(qx - (ax + u * dx), qy - (ay + u * dy))
            best = np.where(valid, np.minimum(best, d), best)
        return best


# -- smoothing ------------------------------------------------------------------------------
@dataclass(frozen=True)
class SmoothingOptions:
    """Options of Route.from_polyline (all lengths in m).

    max_deviation: the bound the reference must keep from the polyline.
    target: what the reweighting aims for (below max_deviation, to leave room for the spline).
    resample: spacing of the points the smoother works on.
    smoothing_length: wavelength (m) below which the smoother removes wiggles (noise, kinks):
        lam = (smoothing_length / (2 pi resample))^6. None (default): chosen from the noise
        of the polyline, see noise_length().
    max_curvature, max_corner_deviation: corners tighter than the car can turn are rounded
        (planning/corners.py); see Route.from_polyline.
    """
    max_deviation: float = 0.5
    target: float = 0.4
    resample: float = 0.5
    smoothing_length: float | None = None
    min_smoothing_length: float = 10.0
    max_smoothing_length: float = 100.0
    max_iterations: int = 60
    #: the largest curvature the car may drive (1/m); None: the package's car
    #: (vehicle_limits.default_steering_limits().max_curvature); inf: no corner rounding
    max_curvature: float | None = None
    #: no rounded corner may leave the polyline by more than this (m, two-sided); None: the
    #: planner's max_corner_deviation_m in config/params.yaml
    max_corner_deviation: float | None = None


def auto_smoothing_length(sigma: float, vertex_spacing: float, opts: "SmoothingOptions") -> float:
    """Smoothing length for a polyline whose points scatter by ``sigma`` (m) about a smooth
    curve and whose vertices are ``vertex_spacing`` (m, 90th percentile) apart: 10 m for
    clean dense data (keeps designed geometry), three vertex spacings for sparse data (so
    the kinks between vertices go), and 10 m + 600 m per m of scatter for noisy data (0.05 m
    -> 40 m: curvature noise would otherwise cap the speed through lateral jerk)."""
    want = max(opts.min_smoothing_length, 3.0 * vertex_spacing,
               opts.min_smoothing_length + 600.0 * sigma)
    return float(np.clip(want, opts.min_smoothing_length, opts.max_smoothing_length))


def _third_difference(n: int, closed: bool):
    if closed:
        rows = np.arange(n)
        data, cols = [], []
        for off, c in zip(range(4), (-1.0, 3.0, -3.0, 1.0)):
            data.append(np.full(n, c))
            cols.append(np.mod(rows + off - 1, n))
        return sparse.csr_matrix((np.concatenate(data), (np.tile(rows, 4), np.concatenate(cols))),
                                 shape=(n, n))
    m = n - 3
    rows = np.arange(m)
    data = np.concatenate([np.full(m, c) for c in (-1.0, 3.0, -3.0, 1.0)])
    cols = np.concatenate([rows + k for k in range(4)])
    return sparse.csr_matrix((data, (np.tile(rows, 4), cols)), shape=(m, n))


def _whittaker(px, py, w, lam, DtD):
    A = (sparse.diags(w) + lam * DtD).tocsc()
    lu = splu(A)
    return lu.solve(w * px), lu.solve(w * py)


def _spread(w: np.ndarray, closed: bool, width: int) -> np.ndarray:
    """Running maximum over +-width samples (so raised weights cover a neighbourhood)."""
    if width <= 0:
        return w
    pad = np.concatenate([w[-width:], w, w[:width]]) if closed else np.pad(w, width, mode="edge")
    win = np.lib.stride_tricks.sliding_window_view(pad, 2 * width + 1)
    return win.max(axis=1)


def smooth_polyline(x, y, closed: bool, opts: SmoothingOptions,
                    relax: Sequence[tuple[float, float]] = (), relax_target: float = 0.0):
    """The smoothed points (every opts.resample m along the polyline), their polyline arc
    lengths, and diagnostics. Within the ``relax`` windows (polyline arc lengths lo, hi) the
    points pull weakly and may stray up to relax_target: the smoother rounds what lies there
    on its own terms (a jog of a lane, an S-bend tighter than the car can steer)."""
    poly = _Polyline(x, y, closed)
    L = poly.length
    n = max(int(round(L / opts.resample)), 4)
    sig = np.arange(n) * (L / n) if closed else np.linspace(0.0, L, n + 1)
    px, py, _ = poly.point_at(sig)
    npts = len(px)
    step = L / n
    D = _third_difference(npts, closed)
    DtD = (D.T @ D).tocsc()
    w = np.ones(npts)
    target = np.full(npts, opts.target)
    for lo, hi in relax:
        inside = (np.mod(sig - lo, L) <= np.mod(hi - lo, L)) if closed else (sig >= lo) & (sig <= hi)
        w[inside] = RELAX_WEIGHT
        target[inside] = max(relax_target, opts.target)
    if not closed:
        # pin the ends: the route starts and ends where the polyline does
        w[0] = w[-1] = 1e6
    sigma = None
    length_s = opts.smoothing_length
    if length_s is None:
        # noise estimate: robust scatter of the points about a light smoothing
        lam0 = (opts.min_smoothing_length / (2.0 * math.pi * step)) ** 6
        lx, ly = _whittaker(px, py, w, lam0, DtD)
        sigma = float(1.4826 * np.median(np.hypot(lx - px, ly - py)))
        seg = np.hypot(np.diff(poly.x), np.diff(poly.y))
        length_s = auto_smoothing_length(sigma, float(np.percentile(seg, 90)), opts)
    lam = (length_s / (2.0 * math.pi * step)) ** 6
    reach = 3.0 * opts.max_deviation + 2.0
    spread = max(1, int(round(3.0 / step)))
    qx, qy = px, py
    dev = np.zeros(npts)
    iterations = 0
    # the polyline's own vertices, measured against the smoothed curve too (two-sided: a
    # smoothed curve can stay near the legs and still cut a corner's vertex)
    vsig = poly.sig[:-1] if closed else poly.sig
    vidx = np.clip(np.round(vsig / step).astype(int), 0, npts - 1)
    for iterations in range(1, opts.max_iterations + 1):
        qx, qy = _whittaker(px, py, w, lam, DtD)
        dev = poly.distance(qx, qy, sig, reach)
        curve = _Polyline(qx, qy, closed)
        dv = curve.distance(poly.x[:len(vsig)], poly.y[:len(vsig)],
                            vsig * (curve.length / L), reach)
        np.maximum.at(dev, vidx, dv)
        if np.all(dev <= target):
            break
        over = dev > target * 0.98
        factor = np.where(over, np.maximum((dev / target) ** 2, 1.0) * 3.0, 1.0)
        w = np.maximum(w, _spread(w * factor, closed, spread))
    info = {"smoothing_length": length_s, "noise_estimate": sigma, "lambda": lam,
            "iterations": iterations, "max_point_deviation": float(dev.max()),
            "reweighted_points": int(np.sum(w > 1.0 + 1e-9))}
    return qx, qy, sig, info


@dataclass(frozen=True, eq=False)
class Route:
    """A smoothed reference path sampled every ``spacing`` m of arc length.

    Arrays: s (m, from 0), x, y (m), heading (rad), curvature (1/m, positive left; the Menger
    curvature of the samples themselves, so it is what anyone recomputes from x, y), and
    speed_limit (m/s, inf = none). Closed routes do not repeat the first sample; their
    length includes the closing stretch.
    """
    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    speed_limit: np.ndarray
    closed: bool = False
    spacing: float = 1.0
    length: float = 0.0
    max_deviation_m: float = 0.0
    source_x: np.ndarray | None = None
    source_y: np.ndarray | None = None
    info: dict = field(default_factory=dict)
    #: the corners rounded to the car's turning circle: one dict each (s_m, x_m, y_m,
    #: point_index, turn_deg, radius_m, deviation_m, start_s_m, end_s_m); deviation_m is
    #: two-sided against the polyline. max_deviation_m is measured away from them.
    corners: tuple = ()
    _xs: object = None   # splines x(s), y(s) for resampling
    _ys: object = None
    _lim_s: np.ndarray | None = None   # speed limit steps: start s of each stretch
    _lim_v: np.ndarray | None = None
    _sig: np.ndarray | None = None     # arc length on the smoothed polyline of each sample
    #: (s, kappa + 1j dkappa/ds) of the continuous path every spacing / FINE_PER_SAMPLE m,
    #: built on first use (curvature_fine)
    _fine: tuple | None = field(default=None, repr=False, compare=False)

    # -- construction -----------------------------------------------------------------------
    @classmethod
    def from_polyline(cls, x: Sequence[float], y: Sequence[float],
                      speed_limit: Sequence[float] | None = None, closed: bool = False,
                      spacing: float = 1.0, smoothing: SmoothingOptions | None = None,
                      **kwargs) -> "Route":
        """Clean, smooth and resample a polyline. ``speed_limit`` (one value per point, m/s)
        applies from its point to the next. Extra keyword arguments override fields of
        SmoothingOptions (e.g. max_deviation=0.3)."""
        opts = smoothing or SmoothingOptions()
        if kwargs:
            unknown = set(kwargs) - set(SmoothingOptions.__dataclass_fields__)
            if unknown:
                raise TypeError(f"unknown smoothing option(s): {', '.join(sorted(unknown))}")
            opts = SmoothingOptions(**{**opts.__dict__, **kwargs})
        if not (spacing > 0 and math.isfinite(spacing)):
            raise PlanningError(f"route: spacing must be positive, got {spacing}", "route")
        if not 0 < opts.target <= opts.max_deviation:
            raise PlanningError("route: smoothing target must be in (0, max_deviation]", "route")
        x, y, lim = clean_polyline(x, y, speed_limit, closed)
        poly = _Polyline(x, y, closed)
        max_k, max_corner = _conditioning(opts)
        attempt = opts
        for _ in range(4):
            qx, qy, sig, info = smooth_polyline(x, y, closed, attempt)
            route = cls._from_points(qx, qy, sig, closed, spacing, x, y, lim, poly, info)
            if np.abs(route.curvature).max() > max_k:
                # corners the car cannot turn: the deviation bound holds away from them
                return cls._round_corners(route, poly, lim, opts, max_k, max_corner)
            if route.max_deviation_m <= opts.max_deviation:
                return route
            # the spline between smoothed points strayed: aim lower and smooth less
            attempt = SmoothingOptions(**{**attempt.__dict__,
                                          "target": attempt.target * 0.7,
                                          "smoothing_length": info["smoothing_length"] * 0.7})
        raise PlanningError(f"route: could not keep the smoothed path within "
                            f"{opts.max_deviation} m of the polyline (best "
                            f"{route.max_deviation_m:.3f} m)", "route")

    @classmethod
    def _round_corners(cls, route0: "Route", poly: "_Polyline", lim, opts: SmoothingOptions,
                       max_k: float, max_corner: float) -> "Route":
        """route0 (smoothed within the deviation bound, but with curvature beyond max_k at
        some corners) with every such corner replaced by a continuous-curvature turn of a
        radius the car can drive (planning/corners.py), then lightly smoothed again; what
        a turn cannot round (an S-bend, a lane's jog) is left to the smoother in a relaxed
        window. Raises PlanningError, naming the place, for a corner that cannot be rounded
        within max_corner of the polyline."""
        closed = route0.closed
        plan = _CornerPlan(route0, poly, max_k, max_corner)
        for _ in range(CORNER_ATTEMPTS):
            (xm, ym, sm, limm), turns, relax = plan.points()
            if lim is None:
                limm = None
            mod = _Polyline(xm, ym, closed)
            light = SmoothingOptions(max_deviation=CORNER_JOIN_DEVIATION,
                                     target=0.8 * CORNER_JOIN_DEVIATION,
                                     resample=opts.resample,
                                     smoothing_length=CORNER_SMOOTHING_LENGTH,
                                     max_curvature=math.inf)
            smu = np.unwrap(sm, period=poly.length) if closed else sm
            windows = [tuple(np.interp([lo, hi], smu, mod.sig[:len(smu)])) for lo, hi in relax]
            qx, qy, sig, info = smooth_polyline(xm, ym, closed, light, windows, max_corner)
            info = dict(route0.info, corner_smoothing=info)
            route = cls._from_points(qx, qy, sig, closed, route0.spacing, poly.x, poly.y,
                                     limm, mod, info)
            over = np.abs(route.curvature) > max_k
            if not over.any():
                break
            # where the result is still too tight: a larger turn there, or a wider window
            plan.tighten(np.interp(route._sig[over], mod.sig[:len(smu)], smu),
                         np.abs(route.curvature[over]))
        else:
            i = int(np.argmax(np.abs(route.curvature)))
            raise PlanningError(f"route: the bends at s={route.s[i]:.0f} m "
                                f"({_place(route.x[i], route.y[i], poly)}) are tighter than the "
                                f"car can turn (radius {1.0 / max_k:.1f} m) within "
                                f"max_corner_deviation {max_corner:g} m of the polyline (corners "
                                f"too close together, an S-bend or a jog): the best rounding "
                                f"keeps a curvature of {abs(route.curvature[i]):.3f} 1/m, the "
                                f"car's limit is {max_k:.3f} 1/m", "route")
        corners, elsewhere = _corner_report(route, poly, turns, relax, sm, mod.sig, max_corner)
        worst = max(corners, key=lambda c: c["deviation_m"])
        if worst["deviation_m"] > max_corner:
            raise PlanningError(_refusal(worst, max_corner), "route")
        if elsewhere > opts.max_deviation:
            raise PlanningError(f"route: away from its {len(corners)} rounded corner(s) the "
                                f"path strays {elsewhere:.2f} m from the polyline, more than "
                                f"{opts.max_deviation} m", "route")
        return dataclasses.replace(route, max_deviation_m=elsewhere, corners=tuple(corners))

    @classmethod
    def from_csv(cls, path: str | Path, closed: bool = False, **kwargs) -> "Route":
        x, y, lim = load_route_csv(path)
        return cls.from_polyline(x, y, speed_limit=lim, closed=closed, **kwargs)

    @classmethod
    def from_samples(cls, x: Sequence[float], y: Sequence[float],
                     speed_limit: Sequence[float] | None = None, closed: bool = False,
                     spacing: float = 1.0) -> "Route":
        """A route that follows already smooth, dense samples (e.g. generated clothoid
        geometry) without smoothing: an interpolating quintic spline, resampled."""
        x, y, lim = clean_polyline(x, y, speed_limit, closed, duplicate_tol=1e-6)
        poly = _Polyline(x, y, closed)
        sig = poly.sig[:-1] if closed else poly.sig
        return cls._from_points(x, y, sig, closed, spacing, x, y, lim, poly,
                                {"smoothing": "none"})

    @classmethod
    def _from_points(cls, qx, qy, sig, closed, spacing, src_x, src_y, lim, poly, info):
        # chord-length parameter of the smoothed points
        if closed:
            qxa, qya = np.append(qx, qx[0]), np.append(qy, qy[0])
            siga = np.append(sig, poly.length)
        else:
            qxa, qya, siga = qx, qy, sig
        u = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(qxa), np.diff(qya)))])
        bc = "periodic" if closed else None
        k = 5 if len(u) > 6 else min(3, len(u) - 1)
        sx = make_interp_spline(u, qxa, k=k, bc_type=bc)
        sy = make_interp_spline(u, qya, k=k, bc_type=bc)
        # arc length of the spline on a fine parameter grid
        uf = np.linspace(0.0, u[-1], max(int(u[-1] / 0.05), 10) + 1)
        dx, dy = sx(uf, 1), sy(uf, 1)
        speed = np.hypot(dx, dy)
        arc = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(uf))])
        length = float(arc[-1])
        nseg = max(int(round(length / spacing)), 2)
        step = length / nseg
        s = np.arange(nseg if closed else nseg + 1) * step
        us = np.interp(s, arc, uf)
        x, y = sx(us), sy(us)
        # arc-length splines for resampling at any s
        if closed:
            sa = np.append(s, length)
            xs = make_interp_spline(sa, np.append(x, x[0]), k=5, bc_type="periodic")
            ys = make_interp_spline(sa, np.append(y, y[0]), k=5, bc_type="periodic")
        else:
            xs = make_interp_spline(s, x, k=min(5, len(s) - 1))
            ys = make_interp_spline(s, y, k=min(5, len(s) - 1))
        heading = np.unwrap(np.arctan2(ys(s, 1), xs(s, 1)))
        curvature = menger_curvature(x, y, closed=closed)
        if not closed and len(s) >= 3:
            # the end samples: one step beyond, on the spline's own extension
            beyond = np.array([-step, length + step])
            ext_x, ext_y = xs(beyond), ys(beyond)
            kk = menger_curvature(np.r_[ext_x[0], x[:2]], np.r_[ext_y[0], y[:2]])
            curvature[0] = kk[1]
            kk = menger_curvature(np.r_[x[-2:], ext_x[1]], np.r_[y[-2:], ext_y[1]])
            curvature[-1] = kk[1]
        # speed limit: the polyline stretch each sample belongs to (through the smoother's
        # map from spline parameter to polyline arc length)
        sig_of_s = np.interp(us, u, siga)
        if lim is None:
            lim_s = np.array([0.0])
            lim_v = np.array([np.inf])
            speed_limit = np.full(len(s), np.inf)
        else:
            lim_v_poly = lim if closed else lim[:-1] if len(lim) > 1 else lim
            seg = np.clip(np.searchsorted(poly.sig, sig_of_s, side="right") - 1, 0,
                          len(lim_v_poly) - 1)
            speed_limit = lim_v_poly[seg]
            change = np.flatnonzero(np.diff(speed_limit) != 0) + 1
            lim_s = np.concatenate([[0.0], s[change]])
            lim_v = np.concatenate([[speed_limit[0]], speed_limit[change]])
        # deviation from the polyline, densely along the spline
        sd = np.linspace(0.0, length, max(int(length / 0.25), 4) + 1)
        ud = np.interp(sd, arc, uf)
        dev = poly.distance(sx(ud), sy(ud), np.interp(ud, u, siga), 3.0 * 0.5 + 5.0)
        info = dict(info)
        info["length_polyline"] = poly.length
        return cls(s=s, x=x, y=y, heading=heading, curvature=curvature, speed_limit=speed_limit,
                   closed=closed, spacing=step, length=length, max_deviation_m=float(dev.max()),
                   source_x=np.asarray(src_x), source_y=np.asarray(src_y), info=info,
                   _xs=xs, _ys=ys, _lim_s=lim_s, _lim_v=lim_v, _sig=sig_of_s)

    # -- queries ----------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.s)

    @property
    def max_corner_deviation_m(self) -> float:
        """The largest two-sided deviation of a rounded corner from the polyline (0: none)."""
        return max((c["deviation_m"] for c in self.corners), default=0.0)

    @property
    def dkappa(self) -> np.ndarray:
        """d curvature / ds (1/m^2), central differences (wrapped if closed)."""
        return _dkappa(self.curvature, self.spacing, self.closed)

    def limit_at(self, s: np.ndarray) -> np.ndarray:
        """Speed limit at arc lengths s (wrapped if closed)."""
        s = np.asarray(s, dtype=float)
        if self.closed:
            s = np.mod(s, self.length)
        idx = np.clip(np.searchsorted(self._lim_s, s + 1e-9, side="right") - 1, 0,
                      len(self._lim_v) - 1)
        return self._lim_v[idx]

    def sample(self, s: np.ndarray) -> dict[str, np.ndarray]:
        """x, y, heading, curvature and speed_limit at arc lengths s (wrapped if closed; for
        an open route s must be within [0, length]). Curvature is the Menger curvature of the
        samples with one extra sample on either side, so it is what anyone recomputes from
        the returned x, y (away from the ends)."""
        s = np.asarray(s, dtype=float)
        if len(s) < 2:
            raise PlanningError("route: sample needs at least two positions", "route")
        d0, d1 = s[1] - s[0], s[-1] - s[-2]
        ext = np.concatenate([[s[0] - d0], s, [s[-1] + d1]])
        q = np.mod(ext, self.length) if self.closed else ext
        if self.closed:
            q = np.where(np.abs(q - self.length) < 1e-9, 0.0, q)
        x, y = self._xs(q), self._ys(q)
        k = menger_curvature(x, y)[1:-1]
        xi, yi = x[1:-1], y[1:-1]
        heading = np.unwrap(np.arctan2(self._ys(q[1:-1], 1), self._xs(q[1:-1], 1)))
        return {"s": s, "x": xi, "y": yi, "heading": heading, "curvature": k,
                "speed_limit": self.limit_at(s)}

    def curvature_continuous(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Curvature (1/m) and its derivative over s (1/m^2) of the continuous path (the
        arc-length splines x(s), y(s) that sample() follows), from their first three
        derivatives (wrapped if closed). Between the samples the curvature peaks and changes
        faster than the samples' own (Menger) curvature and its differences show."""
        s = np.asarray(s, dtype=float)
        q = np.mod(s, self.length) if self.closed else s
        x1, y1 = self._xs(q, 1), self._ys(q, 1)
        x2, y2 = self._xs(q, 2), self._ys(q, 2)
        x3, y3 = self._xs(q, 3), self._ys(q, 3)
        sp2 = x1 * x1 + y1 * y1
        num = x1 * y2 - y1 * x2
        den = sp2 ** 1.5
        kappa = num / den
        # d(kappa)/du, divided by |r'| for d/ds (u is nearly arc length: |r'| ~ 1)
        dnum = x1 * y3 - y1 * x3
        dden = 3.0 * np.sqrt(sp2) * (x1 * x2 + y1 * y2)
        dkappa = (dnum * den - num * dden) / (den * den) / np.sqrt(sp2)
        return kappa, dkappa

    def curvature_fine(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """curvature_continuous() at arc lengths s, linearly interpolated from a table every
        spacing / FINE_PER_SAMPLE m (built once per route: evaluating the splines costs
        ~0.5 microseconds a point, the table lookup a few nanoseconds)."""
        if self._fine is None:
            n = max(int(math.ceil(self.length / self.spacing * FINE_PER_SAMPLE)), 2)
            sf = np.linspace(0.0, self.length, n + 1)
            kf, dkf = self.curvature_continuous(sf)
            # kept on this object (one table for both: kappa + 1j dkappa)
            object.__setattr__(self, "_fine", (sf, kf + 1j * dkf))
        sf, table = self._fine
        s = np.asarray(s, dtype=float)
        if self.closed:
            s = np.mod(s, self.length)     # the table spans [0, length], both ends alike
        both = np.interp(s, sf, table)
        return both.real, both.imag

    def deviation_from(self, px: np.ndarray, py: np.ndarray, closed: bool | None = None,
                       step: float = 0.25) -> float:
        """Max distance from this route (sampled every ``step`` m) to the polyline px, py."""
        poly = _Polyline(np.asarray(px, float), np.asarray(py, float),
                         self.closed if closed is None else closed)
        sd = np.linspace(0.0, self.length, max(int(self.length / step), 4) + 1)
        if self.closed:
            sd = sd[:-1]
        x, y = self._xs(sd), self._ys(sd)
        d = np.full(len(sd), np.inf)
        # global (unrestricted) distance, in chunks
        for i0 in range(0, len(poly.x) - 1, 256):
            ax, ay = poly.x[i0:i0 + 256][:, None], poly.y[i0:i0 + 256][:, None]
            bx, by = poly.x[i0 + 1:i0 + 257][:, None], poly.y[i0 + 1:i0 + 257][:, None]
            m = min(len(ax), len(bx))
            ax, ay, bx, by = ax[:m], ay[:m], bx[:m], by[:m]
            dx, dy = bx - ax, by - ay
            ll = np.maximum(dx * dx + dy * dy, 1e-18)
            u = np.clip(((x - ax) * dx + (y - ay) * dy) / ll, 0.0, 1.0)
            dd = np.hypot(x - (ax + u * dx), y - (ay + u * dy)).min(axis=0)
            d = np.minimum(d, dd)
        return float(d.max())


def _dkappa(k: np.ndarray, step: float, closed: bool) -> np.ndarray:
    if len(k) < 2:
        return np.zeros_like(k)
    if closed:
        return (np.roll(k, -1) - np.roll(k, 1)) / (2.0 * step)
    return np.gradient(k, step)


# -- corners --------------------------------------------------------------------------------
def _conditioning(opts: SmoothingOptions) -> tuple[float, float]:
    """The curvature limit and the corner deviation bound of opts (the package's car and the
    planner's parameters where they are None)."""
    k, d = opts.max_curvature, opts.max_corner_deviation
    if k is None or d is None:
        from .vehicle_limits import default_max_corner_deviation, default_steering_limits
        k = default_steering_limits().max_curvature if k is None else k
        d = default_max_corner_deviation() if d is None else d
    if not (k > 0 and d > 0):
        raise PlanningError("route: max_curvature and max_corner_deviation must be > 0", "route")
    return float(k), float(d)


def _place(x: float, y: float, poly: "_Polyline") -> str:
    """The polyline point nearest (x, y), as a place a user finds in the route file."""
    i = int(np.argmin(np.hypot(poly.x - x, poly.y - y)))
    return f"x={poly.x[i]:.1f}, y={poly.y[i]:.1f}, polyline point {i}"


def _refusal(corner: dict, max_corner: float) -> str:
    if corner["rounding"] == "smoothed":
        return (f"route: the bends at s={corner['s_m']:.0f} m (x={corner['x_m']:.1f}, "
                f"y={corner['y_m']:.1f}, polyline point {corner['point_index']}) are corners "
                f"too close together, an S-bend or a jog: driven no tighter than the car's "
                f"turning circle they leave the polyline by {corner['deviation_m']:.2f} m, more "
                f"than max_corner_deviation {max_corner:g} m")
    return (f"route: the corner at s={corner['s_m']:.0f} m (x={corner['x_m']:.1f}, "
            f"y={corner['y_m']:.1f}, polyline point {corner['point_index']}) turns "
            f"{abs(corner['turn_deg']):.0f} deg; rounded to the car's turning radius of at least "
            f"{corner['radius_m']:.1f} m it leaves the polyline by {corner['deviation_m']:.2f} m, "
            f"more than max_corner_deviation {max_corner:g} m")


class _CornerPlan:
    """How each corner of route0 is rounded: a turn of its own radius, or (an S-bend, a
    lane's jog, corners too close for a turn each) a relaxed window for the smoother."""

    def __init__(self, route0: "Route", poly: "_Polyline", max_k: float, max_corner: float):
        self.route0, self.poly, self.max_k, self.max_corner = route0, poly, max_k, max_corner
        closed = route0.closed
        n = len(route0.s)
        shift = int(np.argmin(np.abs(route0.curvature))) if closed else 0
        roll = (lambda a: np.roll(a, -shift)) if closed else (lambda a: a)
        self.x, self.y, self.k = roll(route0.x), roll(route0.y), roll(route0.curvature)
        self.lim = roll(route0.speed_limit)
        self.h = np.unwrap(roll(route0.heading))
        self.s = roll(np.mod(route0.s - route0.s[shift], route0.length) if closed else route0.s)
        sig = roll(route0._sig)
        if closed:
            sig = np.where(sig < sig[0], sig + poly.length, sig)
        self.sig = sig
        self.n = n
        # the corners: index stretches, each with the radius of its turn
        self.stretches = [list(ab) for ab in corner_stretches(self.k, max_k)]
        self.radius = [CORNER_RADIUS_FACTOR / max_k] * len(self.stretches)
        self.relax: list[list[float]] = []      # [sigma_centre, half_width], original sigma

    def _turn(self, a: int, b: int, radius: float):
        x, y, h, k, n = self.x, self.y, self.h, self.k, self.n
        a0, b0 = max(a - 1, 0), min(b + 1, n - 1)
        # the legs' directions: chords over CORNER_LEG m before and after the stretch (the
        # smoothed curve's own tangent at its ends can swing past the leg near a sharp vertex)
        leg = max(int(round(CORNER_LEG / self.route0.spacing)), 1)
        ia, ib = max(a0 - leg, 0), min(b0 + leg, n - 1)
        ha = math.atan2(y[a0] - y[ia], x[a0] - x[ia]) if ia < a0 else float(h[a0])
        hb = math.atan2(y[ib] - y[b0], x[ib] - x[b0]) if ib > b0 else float(h[b0])
        turn = math.remainder(hb - ha, 2.0 * math.pi)
        if np.sign(turn) != np.sign(k[(a + b) // 2]):
            turn = float(h[b0] - h[a0])
        hb = ha + turn
        t = design_turn((x[a0], y[a0]), ha, (x[b0], y[b0]), hb, turn, radius)
        where = _place(float(x[(a + b) // 2]), float(y[(a + b) // 2]), self.poly)
        if t is None:
            raise PlanningError(
                f"route: the corner at {where} turns {math.degrees(abs(turn)):.0f} deg, "
                f"tighter than the car's turning circle (radius {radius:.1f} m), and is too "
                f"close to a reversal to round within max_corner_deviation "
                f"{self.max_corner:g} m", "route")
        where = _place(*t.vertex, self.poly)
        if t.apex_gap > 3.0 * self.max_corner + 5.0:
            raise PlanningError(
                f"route: the corner at {where} turns {math.degrees(abs(turn)):.0f} deg; "
                f"rounded to the car's turning radius of at least {radius:.1f} m it would "
                f"leave the polyline by several metres, more than max_corner_deviation "
                f"{self.max_corner:g} m", "route")
        ua = np.array([math.cos(ha), math.sin(ha)])
        ub = np.array([math.cos(hb), math.sin(hb)])
        end = np.array(t.vertex) + t.tangent * ub
        s_in = self.s[a0] + float(np.dot(np.array(t.start) - (x[a0], y[a0]), ua))
        s_out = self.s[b0] + float(np.dot(end - (x[b0], y[b0]), ub))
        return t, s_in, s_out, where

    def points(self):
        """(x, y, original sigma, speed limit) of the rounded polyline, the turns
        [(Turn, sigma_in, sigma_out)] and the relaxed windows [(sigma_lo, sigma_hi)]."""
        x, y, s, sig, lim = self.x, self.y, self.s, self.sig, self.lim
        closed = self.route0.closed
        pieces = []
        i = 0
        while i < len(self.stretches):
            a, b = self.stretches[i]
            t, s_in, s_out, where = self._turn(a, b, self.radius[i])
            if not closed and (s_in < -CORNER_END_SLACK or s_out > s[-1] + CORNER_END_SLACK):
                raise PlanningError(
                    f"route: the corner at {where} is too close to the route's "
                    f"{'start' if s_in < 0.0 else 'end'} to round it to the car's turning "
                    f"radius ({self.radius[i]:.1f} m needs {t.tangent:.1f} m of road on "
                    f"either side)", "route")
            if pieces and s_in < pieces[-1][2] + 1.0:
                j = pieces[-1][4]
                pa, pb = self.stretches[j]
                if np.sign(self.k[(pa + pb) // 2]) == np.sign(self.k[(a + b) // 2]):
                    # two turns the same way that overlap: one turn
                    self.stretches[j] = [pa, b]
                    self.radius[j] = max(self.radius[j], self.radius[i])
                    del self.stretches[i], self.radius[i]
                else:
                    # an S-bend too tight for a turn each: the smoother's, in a window
                    self._relax_between(s[pa], s[b])
                    del self.stretches[i], self.radius[i]
                    del self.stretches[j], self.radius[j]
                return self.points()
            pieces.append((t, s_in, s_out, where, i))
            i += 1
        xs, ys, sigs, lims = [], [], [], []
        s_prev = -math.inf
        turns = []
        for t, s_in, s_out, _, _ in pieces:
            keep = (s > s_prev) & (s < s_in - 0.3)
            xs.append(x[keep]), ys.append(y[keep]), sigs.append(sig[keep])
            lims.append(lim[keep])
            tx, ty = t.points()
            sg_in, sg_out = np.interp([s_in, s_out], s, sig)
            xs.append(tx), ys.append(ty)
            sigs.append(np.linspace(sg_in, sg_out, len(tx)))
            v_in, v_out = np.interp([s_in, s_out], s, lim)
            lims.append(np.full(len(tx), min(v_in, v_out)))
            turns.append((t, float(sg_in), float(sg_out)))
            s_prev = s_out + 0.3
        keep = s > s_prev
        xs.append(x[keep]), ys.append(y[keep]), sigs.append(sig[keep]), lims.append(lim[keep])
        xm, ym, sm, lm = (np.concatenate(v) for v in (xs, ys, sigs, lims))
        if closed:
            # start where route0 starts
            i0 = int(np.argmin(np.hypot(xm - self.route0.x[0], ym - self.route0.y[0])))
            xm, ym, sm, lm = (np.roll(v, -i0) for v in (xm, ym, sm, lm))
            sm = np.mod(sm, self.poly.length)
        relax = [(c - w, c + w) for c, w in self.relax]
        return (xm, ym, sm, lm), turns, relax

    def _relax_between(self, s_a: float, s_b: float) -> None:
        """A relaxed window over s_a..s_b (route0's s, rolled)."""
        sg = np.interp([s_a, s_b], self.s, self.sig)
        self.relax.append([float(0.5 * (sg[0] + sg[1])),
                           float(0.5 * (sg[1] - sg[0])) + RELAX_HALF_WIDTH])

    def tighten(self, sig_over: np.ndarray, k_over: np.ndarray) -> None:
        """After a smoothing whose curvature still exceeds max_k at original arc lengths
        sig_over: the turns there get the larger radius the excess asks for, the relaxed
        windows there grow, and a place in neither gets a window of its own."""
        L = self.poly.length
        closed = self.route0.closed
        sig_over = np.asarray(sig_over, float)
        if closed:
            sig_over = self.sig[0] + np.mod(sig_over - self.sig[0], L)
        handled = np.zeros(len(sig_over), bool)
        for i, (a, b) in enumerate(self.stretches):
            lo, hi = np.interp([self.s[max(a - 12, 0)], self.s[min(b + 12, self.n - 1)]],
                               self.s, self.sig)
            near = (sig_over >= lo) & (sig_over <= hi)
            if near.any():
                excess = float(k_over[near].max()) / self.max_k
                self.radius[i] *= max(excess, 1.0) * CORNER_RADIUS_STEP
                handled |= near
        for win in self.relax:
            c, w = win
            near = np.abs(sig_over - c) <= w if not closed else (
                np.abs(np.mod(sig_over - c + L / 2, L) - L / 2) <= w)
            if near.any():
                win[1] = w * RELAX_GROWTH
                handled |= near
        for sg in sig_over[~handled]:
            if not any(abs(sg - c) <= w for c, w in self.relax):
                self.relax.append([float(sg), RELAX_HALF_WIDTH])


def _corner_report(route: "Route", poly: "_Polyline", turns, relax, sm: np.ndarray,
                   mod_sig: np.ndarray, max_corner: float) -> tuple[list[dict], float]:
    """Per corner (a turn, or a relaxed window: ``rounding`` says which), the two-sided
    deviation between route and polyline within the corner's window; and the largest
    two-sided deviation elsewhere."""
    L = poly.length
    closed = route.closed
    # polyline arc length of each route sample: route._sig is its arc length on the rounded
    # polyline, whose points (at arc lengths mod_sig) carry the original arc lengths sm
    smu = np.unwrap(sm, period=L) if closed else sm
    msig = np.interp(route._sig, mod_sig[:len(smu)], smu)      # increasing (not wrapped)
    reach = 2.0 * max_corner + 5.0
    # route -> polyline, densely
    sd = np.arange(0.0, route.length, DEVIATION_STEP)
    xd, yd = route._xs(sd), route._ys(sd)
    hint_d = np.interp(sd, route.s, msig)
    d_route = poly.distance(xd, yd, hint_d, reach)
    # polyline -> route, densely (and every vertex)
    sp = np.union1d(np.arange(0.0, L, DEVIATION_STEP), poly.sig[:-1] if closed else poly.sig)
    px, py, _ = poly.point_at(sp)
    dense = _Polyline(xd, yd, closed)
    def s_of(sig):
        """Route s at polyline arc lengths sig (closed: brought into msig's lap)."""
        sig = np.asarray(sig, float)
        return np.interp(msig[0] + np.mod(sig - msig[0], L) if closed else sig, msig, route.s)

    hint_p = s_of(sp)
    d_poly = dense.distance(px, py, hint_p * (dense.length / route.length), reach)

    def inside(sig_values, lo, hi):
        if closed:
            return np.mod(sig_values - lo, L) <= np.mod(hi - lo, L)
        return (sig_values >= lo) & (sig_values <= hi)

    hd = np.mod(hint_d, L) if closed else hint_d
    rest_route = np.ones(len(sd), bool)
    rest_poly = np.ones(len(sp), bool)
    items = [(sg_in, sg_out, t) for t, sg_in, sg_out in turns]
    items += [(lo, hi, None) for lo, hi in relax]
    corners = []
    for sg_in, sg_out, t in items:
        lo, hi = sg_in - CORNER_WINDOW, sg_out + CORNER_WINDOW
        if closed:
            lo, hi = np.mod(lo, L), np.mod(hi, L)
        wr, wp = inside(hd, lo, hi), inside(sp, lo, hi)
        rest_route &= ~wr
        rest_poly &= ~wp
        dev = max(float(d_route[wr].max(initial=0.0)), float(d_poly[wp].max(initial=0.0)))
        s_in, s_out = float(s_of(sg_in)), float(s_of(sg_out))
        on = inside(np.mod(msig, L) if closed else msig, np.mod(sg_in, L) if closed else sg_in,
                    np.mod(sg_out, L) if closed else sg_out)
        if t is not None:
            vx, vy = t.vertex
            turn, radius, rounding = math.degrees(t.turn), t.radius, "turn"
        else:
            # the smoother's: the vertex where the polyline turns most, the route's own turn
            iv_in = np.flatnonzero(wp)
            iv = iv_in[np.argmax(d_poly[iv_in])] if len(iv_in) else 0
            vx, vy = px[iv], py[iv]
            turn = math.degrees(float(np.sum(route.curvature[on]) * route.spacing))
            radius = 1.0 / max(float(np.abs(route.curvature[on]).max(initial=0.0)), 1e-9)
            rounding = "smoothed"
        iv = int(np.argmin(np.hypot(poly.x - vx, poly.y - vy)))
        corners.append({
            "s_m": round(float(s_of(0.5 * (sg_in + sg_out))), 1),
            "x_m": round(float(poly.x[iv]), 2),
            "y_m": round(float(poly.y[iv]), 2), "point_index": iv,
            "turn_deg": round(turn, 1), "radius_m": round(radius, 2),
            "deviation_m": round(dev, 3),
            "start_s_m": round(s_in, 1), "end_s_m": round(s_out, 1), "rounding": rounding})
    corners.sort(key=lambda c: c["s_m"])
    elsewhere = max(float(d_route[rest_route].max(initial=0.0)),
                    float(d_poly[rest_poly].max(initial=0.0)))
    return corners, elsewhere
