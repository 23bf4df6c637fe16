"""Replanning while driving: where to start the new plan, and the trajectory that joins it to
the one the car is following (docs/planner.md, "Replanning while driving").

A replan takes time (a solve, under load up to seconds), and the car drives on the old plan
meanwhile. So the new plan starts where the old plan has the car ``lookahead`` seconds after
the request (``choose_start``), and the published trajectory is the old plan from just
behind the car up to that start, followed by the new plan (``stitch``): at the car's
position it is the old plan, so the controller's reference does not jump, and s, t, v and
a_x are continuous at the seam (v and a_x because the new plan starts with the old plan's
values there; t because it is carried over).

Pure numpy, no rclpy. Arc lengths are those of the previous profile (on a closed route they
keep growing past the route's length, as the profile's own s).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .errors import PlanningError
from .velocity import COLUMNS, Profile

#: Relative tolerance when the old part of a stitched trajectory is judged against the new
#: OPM (the old plan was planned 0.2 % inside its own limits).
PREFIX_TOL = 0.005


@dataclass(frozen=True)
class Start:
    """Where a replan starts. ``stitch`` True: at ``s`` of the previous profile, with its
    speed ``v`` and acceleration ``a`` there, ``t`` its plan time there; the new plan is to
    be joined to the previous one with :func:`stitch`; ``lookahead`` the one used. False: no
    stitching (``reason`` says why); the caller plans from the car's own state as it is."""
    stitch: bool
    reason: str
    s: float = math.nan
    v: float = math.nan
    a: float = math.nan
    t: float = math.nan
    lookahead: float = math.nan


def state_at(prof: Profile, s: float) -> tuple[float, float, float]:
    """(v, a_x, t) of the profile at arc length s (clamped to its ends), between samples as
    the planner's own model has them: a_x linear in s, v^2 quadratic
    (v^2 = v_i^2 + 2 a_i d + (a_i+1 - a_i) d^2 / h, which meets v_i+1 at d = h), and t
    advanced by 2 d / (v_i + v) as the planner times its samples. A linear interpolation of
    v is off by a few mm/s, which a finite difference of the jerk across the seam shows as
    several percent."""
    ss = prof.s
    s = min(max(float(s), float(ss[0])), float(ss[-1]))
    i = min(max(int(np.searchsorted(ss, s, side="right")) - 1, 0), len(ss) - 2)
    d, h = s - float(ss[i]), float(ss[i + 1] - ss[i])
    v_i, a_i, a_j = float(prof.v[i]), float(prof.a_x[i]), float(prof.a_x[i + 1])
    a = a_i + (a_j - a_i) * d / h
    v = math.sqrt(max(v_i * v_i + 2.0 * a_i * d + (a_j - a_i) * d * d / h, 0.0))
    t = float(prof.t[i]) + (2.0 * d / (v_i + v) if v_i + v > 1e-9 else
                            float(prof.t[i + 1] - prof.t[i]) * d / h)
    return v, a, t


def time_at(prof: Profile, s: float) -> float:
    """Plan time of the profile at arc length s (clamped to its ends)."""
    return state_at(prof, s)[2]


def choose_start(prev: Profile | None, s_car: float | None, lookahead_s: float,
                 v_car: float | None = None, speed_tolerance: float = math.inf,
                 same_route: bool = True, v_min: float = 0.5,
                 min_remaining_m: float = 5.0) -> Start:
    """The start of a replan: the previous profile's state ``lookahead_s`` seconds of plan
    time after the car's position ``s_car`` (arc length on prev), or why not to stitch.

    No stitching when there is no previous profile or no position, the route changed, the
    car is not on the previous profile (before its start or past its end), the previous
    profile would have ended by then (less than ``min_remaining_m`` left after the start),
    the measured speed ``v_car`` differs from the plan's there by more than
    ``speed_tolerance`` (the car does not follow it: start from the car's own state), or the
    plan is at (or near) rest there (slower than ``v_min``: a start from rest is planned
    from rest, with its fine sampling)."""
    if prev is None:
        return Start(False, "no previous plan")
    if not same_route:
        return Start(False, "route changed")
    if s_car is None or not math.isfinite(s_car):
        return Start(False, "no position")
    if not (isinstance(lookahead_s, (int, float)) and math.isfinite(lookahead_s)
            and lookahead_s >= 0):
        raise PlanningError(f"lookahead must be a number >= 0 s, got {lookahead_s!r}", "config")
    s, t = prev.s, prev.t
    if s_car < s[0] - 1.0 or s_car > s[-1]:
        return Start(False, f"car at s={s_car:.1f} m is not on the previous plan "
                            f"({s[0]:.1f}-{s[-1]:.1f} m)")
    s_car = max(s_car, float(s[0]))
    v_plan = state_at(prev, s_car)[0]
    if v_car is not None and abs(v_car - v_plan) > speed_tolerance:
        return Start(False, f"measured speed {v_car:.2f} m/s differs from the plan's "
                            f"{v_plan:.2f} m/s")
    t_start = time_at(prev, s_car) + float(lookahead_s)
    if t_start >= t[-1]:
        return Start(False, "previous plan ended")
    s_start = float(np.interp(t_start, t, s))
    if s[-1] - s_start < min_remaining_m:
        return Start(False, "previous plan ended")
    v, a, t_at = state_at(prev, s_start)
    if v < v_min:
        return Start(False, f"at rest on the plan (v={v:.2f} m/s)")
    return Start(True, "stitch", s=s_start, v=v, a=a, t=t_at, lookahead=float(lookahead_s))


def stitch(prev: Profile, new: Profile, seam_s: float, s_from: float,
           route_length: float | None = None) -> Profile:
    """The previous profile from the last sample at or before ``s_from`` (just behind the
    car) up to ``seam_s``, then ``new``, which must start there (at ``seam_s``, or at
    ``seam_s`` modulo ``route_length`` on a closed route), with prev's speed and acceleration.
    If ``s_from`` is past the seam (the car passed it while the new plan was solved), the
    result is the new profile from the last sample at or before ``s_from``.

    t starts at 0 at the first sample and is continuous: the segment from the last old
    sample to the seam takes ``2 ds / (v_i + v_seam)`` (the planner's own rule), the new
    plan's times follow. Returns a Profile with the new plan's OPM and solver figures, and
    ``info`` keys ``seam_s``, ``seam_t`` (time of the seam in the result), ``prefix_points``
    (samples from prev), ``stitched``, ``t0_prev`` (the first point's time on prev's clock,
    continued past the seam by the new plan: a car at prev time T is at time
    T - t0_prev of the result). Raises PlanningError if new does not start at the seam."""
    if not isinstance(prev, Profile) or not isinstance(new, Profile):
        raise PlanningError("stitch: prev and new must be Profiles", "state")
    shift = float(seam_s) - float(new.s[0])
    if route_length is not None and route_length > 0:
        shift = route_length * round(shift / route_length)   # whole laps
    else:
        shift = 0.0
    if abs(new.s[0] + shift - seam_s) > 1e-6 * max(1.0, abs(seam_s)):
        raise PlanningError(f"stitch: the new plan starts at s={new.s[0]:.3f} m, not at the "
                            f"seam {seam_s:.3f} m", "state")
    v_seam = state_at(prev, seam_s)[0]
    if abs(new.v[0] - v_seam) > 1e-6 + 1e-6 * v_seam:
        raise PlanningError(f"stitch: the new plan starts at v={new.v[0]:.3f} m/s, the old "
                            f"one has {v_seam:.3f} m/s at the seam", "state")
    cols_new = {c: np.asarray(getattr(new, c), float).copy() for c in COLUMNS}
    cols_new["s"] = cols_new["s"] + shift
    # headings on a closed route: continue the old plan's winding
    h_prev = float(np.interp(seam_s, prev.s, np.unwrap(prev.heading)))
    cols_new["heading"] = cols_new["heading"] + 2 * math.pi * round(
        (h_prev - cols_new["heading"][0]) / (2 * math.pi))
    cols_new["t"] = cols_new["t"] - cols_new["t"][0]
    lim_new = (np.asarray(new.speed_limit, float) if new.speed_limit is not None
               else np.full(len(new.s), np.inf))

    spacing = float(np.median(np.diff(prev.s))) if len(prev.s) > 1 else 1.0
    i0 = max(int(np.searchsorted(prev.s, s_from, side="right")) - 1, 0)
    # old samples strictly before the seam, none closer to it than 0.3 of a spacing (a
    # sliver of a segment would make a noisy measurement of the jerk there)
    i1 = int(np.searchsorted(prev.s, seam_s - 0.3 * spacing, side="left"))
    if s_from >= seam_s or i1 <= i0:
        # nothing of the old plan is ahead of the car: the new plan from behind the car
        j0 = max(int(np.searchsorted(cols_new["s"], s_from, side="right")) - 1, 0)
        if len(cols_new["s"]) - j0 < 2:
            raise PlanningError("stitch: the car is past the new plan", "state")
        cols = {c: cols_new[c][j0:] for c in COLUMNS}
        cols["t"] = cols["t"] - cols["t"][0]
        out = replace(new, **cols, speed_limit=lim_new[j0:].copy(), info=dict(new.info))
        # (seam_t: the seam's time relative to the first point, negative: behind it)
        out.info.update(stitched=False, prefix_points=0, seam_s=float(seam_s),
                        seam_t=-float(cols_new["t"][j0]),
                        t0_prev=state_at(prev, seam_s)[2] + float(cols_new["t"][j0]))
        return out
    sel = slice(i0, i1)
    cols_old = {c: np.asarray(getattr(prev, c), float)[sel].copy() for c in COLUMNS}
    cols_old["heading"] = np.unwrap(np.asarray(prev.heading, float))[sel]
    t_old = cols_old["t"] - cols_old["t"][0]
    t_seam = float(t_old[-1] + 2.0 * (seam_s - cols_old["s"][-1])
                   / max(cols_old["v"][-1] + v_seam, 1e-9))
    cols = {c: np.concatenate([cols_old[c], cols_new[c]]) for c in COLUMNS}
    cols["t"] = np.concatenate([t_old, t_seam + cols_new["t"]])
    lim_old = (np.asarray(prev.speed_limit, float)[sel] if prev.speed_limit is not None
               else np.full(i1 - i0, np.inf))
    info = dict(new.info)
    info.update(stitched=True, prefix_points=int(i1 - i0), seam_s=float(seam_s),
                seam_t=t_seam, t0_prev=float(prev.t[i0]))
    # the old part is the old OPM's: if it is outside the new one, the trajectory is
    # flagged as started outside ('previous_plan'), inside from the seam at the earliest
    prefix_out = new.opm is not None and not bool(np.all(
        new.opm.accel_inside(cols_old["a_x"], cols_old["a_y"], PREFIX_TOL)
        & new.opm.jerk_inside(cols_old["j_x"], cols_old["j_y"], PREFIX_TOL)))
    if new.started_outside:
        inside_from = float(new.inside_from_s + shift)
    else:
        inside_from = float(seam_s) if prefix_out else float(cols["s"][0])
    reasons = new.outside_reasons + (("previous_plan",) if prefix_out else ())
    return replace(new, **cols, speed_limit=np.concatenate([lim_old, lim_new]),
                   a0=float(cols_old["a_x"][0]), v0=float(cols_old["v"][0]),
                   started_outside=new.started_outside or prefix_out,
                   outside_reasons=reasons, inside_from_s=inside_from, info=info)
