"""The figures of a drive, from its samples: compliance with the OPM in force, per segment (a
change of preference: the first OPM, the transition under the more lenient of both, the new
one), the lateral error from the path in force, travel time, the lane change, and whether the
goals were met. No rclpy, no processes: the closed loop (tools/closed_loop.py), the recording
tool (tools/recording.py), the demo, the benches and the tests all call these.

``drive_metrics(data, opm, cols, t_plan, change, speed_scale, in_force)`` reads of ``data``
what a drive's recorder holds (``truth``: (stamp ns, x, y, yaw, vx, vy, yaw rate); ``accel``,
``jerk``: stamp ns -> (x, y); ``est_accel``, ``est_jerk``: (stamp s, x, y); ``model_t``: stamp
ns -> the model's own time, optional).
"""
from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .opm import OPM

#: Evaluation rate, Hz of simulated time (the paper's 10 Hz); mock_vehicle publishes the ground
#: truth at this rate (model steps divide evenly: 200 Hz / 10).
SAMPLE_HZ = 10.0

DEPART_SPEED = 0.01         # m/s: the car has left
REST_SPEED = 0.005          # m/s: the car is at rest
END_RADIUS = 2.0            # m from the end of the path: "at the end"

#: Relative tolerance of the check of a plan against the OPM (its grid's rounding).
PLAN_TOL = 0.01
#: s after a change of preference's transition ends in the plan before the new OPM is the
#: one the car must meet: the controller's actuator lags (about 0.3 s) and its plan clock.
TRANSITION_MARGIN_S = 1.0
#: The goals of a drive (the bench's and the tests'): true accel and jerk compliance, lateral
#: error, travel time against the plan, and no command past the bridge's deadline.
GOALS = {"accel_compliance_pct": 99.0, "jerk_compliance_pct": 99.0, "lateral_error_max_m": 0.05,
         "travel_vs_plan": 0.02, "command_deadline_misses": 0}


def goal_misses(res: Mapping, travel: bool = True) -> list[str]:
    """Which of GOALS a drive's result misses (empty: all met); a drive that did not end at
    rest at the end of its route misses all. travel False: a drive whose plan changed on the
    way (a change of preference) is not held to the first plan's time."""
    if res.get("outcome") != "rest_at_end" or not res.get("reached_end"):
        return [f"did not come to rest at the end: {res.get('outcome')}"]
    out = []
    for k in ("accel_compliance_pct", "jerk_compliance_pct"):
        if not res.get(k, 0.0) >= GOALS[k]:
            out.append(f"{k} {res.get(k)} < {GOALS[k]}")
    if not res.get("lateral_error_max_m", math.inf) <= GOALS["lateral_error_max_m"]:
        out.append(f"lateral_error_max_m {res.get('lateral_error_max_m')} > "
                   f"{GOALS['lateral_error_max_m']}")
    if travel:
        ratio = res.get("travel_time_s", math.nan) / res.get("planned_time_s", math.nan)
        if not abs(ratio - 1.0) <= GOALS["travel_vs_plan"]:
            out.append(f"travel {res.get('travel_time_s')} s vs planned "
                       f"{res.get('planned_time_s')} s: {100 * (ratio - 1):+.2f} %")
    misses = res.get("command_deadline_misses")
    if misses is None or misses > GOALS["command_deadline_misses"]:
        out.append(f"command_deadline_misses {misses} (the bridge's record)")
    return out


def transition_end(change: dict, speed_scale: float) -> float:
    """Stamp (s) from which the OPM chosen by a change of preference is the one to meet: the
    new plan's last sample outside it (the planner's transition), re-timed as the controller
    re-times the plan (speed_scale), or the new plan's arrival if later, plus
    TRANSITION_MARGIN_S for the car to follow (its actuator lags)."""
    cols, new = change["cols"], change["opm"]
    if cols is None:                      # no new plan came: the old one stays in force
        return math.inf
    t, a_x, a_y = cols["t"], cols["a_x"], cols["a_y"]
    j_x = np.concatenate([[0.0], np.diff(a_x) / np.maximum(np.diff(t), 1e-6)])
    j_y = np.concatenate([[0.0], np.diff(a_y) / np.maximum(np.diff(t), 1e-6)])
    outside = ~(new.accel_inside(a_x, a_y, PLAN_TOL) & new.jerk_inside(j_x, j_y, PLAN_TOL))
    t_last = float(t[np.nonzero(outside)[0][-1]] - t[0]) if outside.any() else 0.0
    return max(change["arrival"], change["stamp"] + t_last / speed_scale) + TRANSITION_MARGIN_S


def drive_metrics(rec, opm: OPM, cols: dict, t_plan: float,
             change: dict | None = None, speed_scale: float = 1.0,
             in_force: Sequence[tuple[float, dict]] | None = None) -> dict:
    from .control.reference import Reference
    dt = 1.0 / SAMPLE_HZ
    truth = sorted(rec.truth)
    if len(truth) < 3:
        raise ValueError("no ground truth recorded")
    tr = np.array(truth, dtype=float)
    stamp_ns = np.array([t[0] for t in truth], dtype=np.int64)
    stamp = stamp_ns * 1e-9
    x, y, vx, vy = tr[:, 1], tr[:, 2], tr[:, 4], tr[:, 5]
    speed = np.hypot(vx, vy)
    # consecutive messages are dt of simulated time apart; a lost message shows as a stamp
    # gap (on the wall clock the stamps jitter by the publishing: hence the rounding)
    model_t = getattr(rec, "model_t", None) or {}
    if model_t and all(int(k) in model_t for k in stamp_ns):
        # the model's own time (mock_vehicle's record): its samples are exactly dt apart
        # in both modes, a lost one a gap; on the wall clock the stamps jitter with the
        # publishing, and the model time is what the physics (and so the jerk) runs on
        t_model = np.array([model_t[int(k)] for k in stamp_ns])
        gaps = np.diff(t_model) > 1.6 * dt
        t_sim = t_model - t_model[0]
    else:
        gaps = np.diff(stamp) > 1.6 * dt
        steps = np.concatenate([[0], np.cumsum(np.where(
            gaps, np.maximum(np.round(np.diff(stamp) / dt), 1), 1))])
        t_sim = steps * dt
    ax = np.array([rec.accel.get(int(k), (math.nan, math.nan))[0] for k in stamp_ns])
    ay = np.array([rec.accel.get(int(k), (math.nan, math.nan))[1] for k in stamp_ns])
    jxi = np.array([rec.jerk.get(int(k), (math.nan, math.nan))[0] for k in stamp_ns])
    jyi = np.array([rec.jerk.get(int(k), (math.nan, math.nan))[1] for k in stamp_ns])

    geo = Reference.from_arrays(**cols)
    s = np.empty(len(x))
    e_y = np.empty(len(x))
    hint = None
    for i in range(len(x)):
        p = geo.project(float(x[i]), float(y[i]), hint, window=40)
        hint = p.index
        s[i], e_y[i] = p.s, p.e_y
    if in_force:
        # a lane change: the lateral error from the trajectory in force at each sample (the
        # newest whose stamp is not after the sample's), arc length and end on the last one
        geo = Reference.from_arrays(**in_force[-1][1])
        s, _ = project_all(geo, x, y)
        k_of = np.clip(np.searchsorted(np.array([st for st, _ in in_force]), stamp,
                                       side="right") - 1, 0, len(in_force) - 1)
        for k in np.unique(k_of):
            sel = np.nonzero(k_of == k)[0]
            e_y[sel] = project_all(Reference.from_arrays(**in_force[k][1]), x[sel], y[sel])[1]
    after = stamp >= t_plan - 0.5
    moving = np.nonzero(after & (speed > DEPART_SPEED))[0]
    out: dict = {"samples_recorded": int(len(x)), "sample_gaps": int(np.sum(gaps))}
    if len(moving) == 0:
        out.update(departed=False, reached_end=False)
        return out
    i0 = int(moving[0])
    rest = np.nonzero((np.arange(len(x)) > i0) & (speed < REST_SPEED)
                      & (s > geo.s_end - END_RADIUS))[0]
    i1 = int(rest[0]) if len(rest) else len(x) - 1
    w = slice(i0, i1 + 1)
    # mean jerk over each sample interval (the change of the true acceleration), not across
    # a gap
    jx = np.full(len(x), math.nan)
    jy = np.full(len(x), math.nan)
    d_t = np.diff(t_sim)
    jx[1:] = np.diff(ax) / d_t
    jy[1:] = np.diff(ay) / d_t
    ok = np.ones(len(x), bool)
    ok[1:] = ~gaps
    # a sample whose acceleration message was lost is left out (and counted), not judged
    have_a = np.isfinite(ax) & np.isfinite(ay)
    have_j = np.isfinite(jx) & np.isfinite(jy)
    jw = np.arange(len(x))[w][ok[w] & have_j[w]]

    # the OPM in force at each sample: the first; with a change of preference, the more
    # lenient of both from the request to the end of the planner's transition, the new one
    # after it
    opms = [opm]
    which = np.zeros(len(x), dtype=int)
    segments = [{"opm": opm.as_dict(), "from_s": 0.0}]
    if change is not None:
        t_trans = transition_end(change, speed_scale)
        opms += [opm.lenient(change["opm"]), change["opm"]]
        which[stamp >= change["t"]] = 1
        which[stamp >= t_trans] = 2
        segments += [{"opm": opms[1].as_dict(), "from_s": change["t"]},
                     {"opm": opms[2].as_dict(), "from_s": t_trans}]

    def inside(idx, a_x, a_y, j_x=None, j_y=None) -> np.ndarray:
        """Which of the samples idx are inside the OPM in force at each."""
        mask = np.zeros(len(idx), bool)
        for k, o in enumerate(opms):
            sel = which[idx] == k
            m = o.accel_inside(a_x[sel], a_y[sel])
            if j_x is not None:
                m = m & o.jerk_inside(j_x[sel], j_y[sel])
            mask[sel] = m
        return mask

    def pct(mask) -> float:
        return 100.0 * float(np.mean(mask)) if len(mask) else math.nan

    # estimates: the newest at each sample's stamp
    ea = np.array(sorted(rec.est_accel)) if rec.est_accel else np.zeros((0, 3))
    ej = np.array(sorted(rec.est_jerk)) if rec.est_jerk else np.zeros((0, 3))

    def newest(table, t):
        if len(table) == 0:
            return np.full((len(t), 2), math.nan)
        # (1 us: a stamp read back from text must still find the estimate of its own instant)
        k = np.clip(np.searchsorted(table[:, 0], t + 1e-6, side="right") - 1, 0,
                    len(table) - 1)
        return table[k, 1:3]
    iw = np.arange(len(x))[w]
    est_a = newest(ea, stamp[w])
    est_j = newest(ej, stamp[w])
    aw = iw[have_a[w]]
    in_accel = inside(aw, ax[aw], ay[aw])
    in_jerk = inside(jw, np.zeros(len(jw)), np.zeros(len(jw)), jx[jw], jy[jw])
    have_ji = np.isfinite(jxi) & np.isfinite(jyi)
    iiw = iw[have_ji[w]]
    in_inst = inside(iiw, np.zeros(len(iiw)), np.zeros(len(iiw)), jxi[iiw], jyi[iiw])
    in_est_a = inside(iw, est_a[:, 0], est_a[:, 1])
    in_est_j = inside(iw, np.zeros(len(iw)), np.zeros(len(iw)), est_j[:, 0], est_j[:, 1])
    for k, seg in enumerate(segments):
        sel, sel_a, sel_j = which[iw] == k, which[aw] == k, which[jw] == k
        seg.update(samples=int(np.sum(sel)), accel_compliance_pct=pct(in_accel[sel_a]),
                   jerk_compliance_pct=pct(in_jerk[sel_j]),
                   jerk_compliance_estimated_pct=pct(in_est_j[sel]))
    ey = e_y[w]
    rested = len(rest) > 0
    out.update({
        "departed": True,
        "reached_end": bool(rested and abs(geo.s_end - s[i1]) <= END_RADIUS),
        "travel_time_s": float(t_sim[i1] - t_sim[i0]) if rested else math.nan,
        "samples": int(i1 - i0 + 1),
        # samples of the drive left out for a lost message (accel; jerk: either end's)
        "samples_missing_accel": int(len(iw) - len(aw)),
        "samples_missing_jerk": int(np.sum(ok[w]) - len(jw)),
        "accel_compliance_pct": pct(in_accel),
        "jerk_compliance_pct": pct(in_jerk),
        "jerk_compliance_instant_pct": pct(in_inst),
        "accel_compliance_estimated_pct": pct(in_est_a),
        "jerk_compliance_estimated_pct": pct(in_est_j),
        "lateral_error_max_m": float(np.max(np.abs(ey))),
        "lateral_error_rms_m": float(np.sqrt(np.mean(ey ** 2))),
        "end_error_m": float(geo.s_end - s[i1]),
        "max_a_x": float(np.nanmax(ax[w])), "min_a_x": float(np.nanmin(ax[w])),
        "max_abs_a_y": float(np.nanmax(np.abs(ay[w]))),
        "max_abs_j_x": float(np.nanmax(np.abs(jx[jw]))) if len(jw) else math.nan,
        "max_abs_j_y": float(np.nanmax(np.abs(jy[jw]))) if len(jw) else math.nan,
        "max_abs_j_x_instant": float(np.nanmax(np.abs(jxi[w]))),
        "max_abs_j_y_instant": float(np.nanmax(np.abs(jyi[w]))),
        "max_speed_mps": float(np.max(speed[w])),
    })
    if change is not None:
        out["opm_segments"] = segments
    # where the acceleration and the jerk left the OPM in force (for the report)
    bad_a = aw[~in_accel]
    bad_j = jw[~in_jerk]

    def where(i) -> dict:
        return {"t_s": round(float(t_sim[i] - t_sim[i0]), 2), "s_m": round(float(s[i]), 1),
                "v_mps": round(float(speed[i]), 2), "a_x": round(float(ax[i]), 3),
                "a_y": round(float(ay[i]), 3), "j_x": round(float(jx[i]), 3),
                "j_y": round(float(jy[i]), 3)}
    out["accel_violations"] = [where(i) for i in bad_a[:20]]
    out["jerk_violations"] = [where(i) for i in bad_j[:20]]
    out["_series"] = {"t_sim": t_sim - t_sim[i0], "stamp": stamp, "x": x, "y": y,
                      "speed": speed, "s": s, "e_y": e_y, "a_x": ax, "a_y": ay, "j_x": jx,
                      "j_y": jy, "j_x_inst": jxi, "j_y_inst": jyi, "opm_index": which,
                      # the lateral limits of the OPM in force at each sample
                      "a_y_max": np.array([opms[k].a_y_max for k in which]),
                      "j_y_max": np.array([opms[k].j_y_max for k in which]),
                      "i0": np.array(i0), "i1": np.array(i1), "est_a": ea, "est_j": ej}
    return out


def project_all(geo, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Arc length and lateral error of each point (x, y) on a control.reference.Reference."""
    s, e_y = np.empty(len(x)), np.empty(len(x))
    hint = None
    for i in range(len(x)):
        p = geo.project(float(x[i]), float(y[i]), hint, window=40)
        hint = p.index
        s[i], e_y[i] = p.s, p.e_y
    return s, e_y


#: The span in the lane_change node's answer: "... to lane 1: 75.0 m from s=120.3 m to
#: s=195.3 m of the route ..."
_SPAN = re.compile(r"to lane (-?\d+): ([0-9.]+) m from s=([0-9.]+) m to s=([0-9.]+) m")


def lane_change_metrics(series: dict, route_path: Path, opm: OPM | None, lc: dict) -> dict:
    """The lane change's figures from the samples of drive_metrics (its ``_series``): the
    span the lane_change node named, the car's offset from the route at the end, |a_y|, |j_y|
    and the lateral error during the manoeuvre, each against the OPM in force at the sample."""
    from .planning.lane_change import locate
    from .planning.route import Route
    out: dict = {"direction": lc["direction"], "accepted": lc["accepted"],
                 "message": lc["message"], "requested_s": lc.get("requested_s"),
                 "new_plan": lc.get("cols") is not None,
                 "new_plan_after_s": lc.get("new_plan_after_s")}
    span = _SPAN.search(lc["message"]) if lc["accepted"] else None
    if span is None:
        return out
    lane, length, s0, s1 = int(span.group(1)), *(float(g) for g in span.groups()[1:])
    out.update(lane_to=lane, length_m=length, s_start=s0, s_end=s1)
    route = Route.from_csv(route_path, closed=False)
    i0, i1 = int(series["i0"]), int(series["i1"])
    x, y = series["x"], series["y"]
    s_route = np.full(len(x), math.nan)
    offset = np.full(len(x), math.nan)
    hint = None
    for i in range(i0, i1 + 1):
        c = locate(route, float(x[i]), float(y[i]), 0.0, 0.0, hint_s=hint)
        hint = c.s
        s_route[i], offset[i] = c.s, c.offset
    during = np.nonzero((s_route >= s0) & (s_route <= s1))[0]
    out["final_offset_m"] = float(offset[i1])
    if len(during) == 0:
        return out
    a_y, j_y, e_y = series["a_y"][during], series["j_y"][during], series["e_y"][during]
    # against the OPM in force at each sample (a change of preference before the lane change:
    # the new one, or the more lenient of both in the transition); opm only for samples of
    # an older drive's series without the limits
    if "a_y_max" in series:
        a_lim, j_lim = series["a_y_max"][during], series["j_y_max"][during]
    else:
        a_lim, j_lim = np.full(len(during), opm.a_y_max), np.full(len(during), opm.j_y_max)
    fin = np.isfinite(j_y)
    out.update({
        "samples": int(len(during)),
        "max_abs_a_y": float(np.nanmax(np.abs(a_y))),
        "max_abs_j_y": float(np.nanmax(np.abs(j_y))),
        "max_abs_j_y_instant": float(np.nanmax(np.abs(series["j_y_inst"][during]))),
        "a_y_inside_pct": 100.0 * float(np.mean(np.abs(a_y) <= a_lim)),
        "j_y_inside_pct": 100.0 * float(np.mean(np.abs(j_y[fin]) <= j_lim[fin])),
        "a_y_max_in_force": float(np.max(a_lim)), "j_y_max_in_force": float(np.max(j_lim)),
        "lateral_error_max_m": float(np.max(np.abs(e_y))),
        "speed_min_mps": float(np.min(series["speed"][during])),
        "speed_max_mps": float(np.max(series["speed"][during])),
    })
    return out
