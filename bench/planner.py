"""Benchmark of the velocity planner (issue 3): prints one JSON document.

    .venv/bin/python bench/planner.py                  # all routes, all three OPMs
    .venv/bin/python bench/planner.py --quick          # no fine-grid reference on 20 km
    .venv/bin/python bench/planner.py --routes urban   # one route

For each route (the 1.3 km urban block rest to rest, config/routes/rural_curvy.csv, and a
~20 km route generated here) and each OPM (cautious, aggressive, road_test):

- the planner: median of --repeats solves after one cold solve (which builds the NLPs);
- the limits, measured independently from the output columns s, x, y, v, t with two
  different finite-difference stencils (opm_control.planning.check and the forward-difference
  one below); curvature recomputed from the output x, y;
- the travel time against a reference solve on a 4x finer grid (ds = 0.25 m, every
  sample an NLP node, no margin);
- toppra 0.6.10 (time-optimal with a_x and a_y limits only, no jerk) on the same path, same
  run: its travel time, solve time and (jerk) violations, and the ratios planner/toppra.

Machine-independent numbers are the ratios; absolute times are printed for the record, both
wall-clock and CPU time of the calling thread (on a shared machine the wall time of a 30 ms
solve varies by 2x with the neighbours' load; CPU time much less).
"""
from __future__ import annotations

import argparse
import json
import logging
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from opm_control.opm import preset  # noqa: E402
from opm_control.planning import check, routes  # noqa: E402
from opm_control.planning.route import Route  # noqa: E402
from opm_control.planning.velocity import KMH, PlannerConfig, VelocityPlanner  # noqa: E402

OPMS = ("cautious", "aggressive", "road_test")
LIMITS = ("a_x_max", "a_x_min", "a_y_max", "j_x_max", "j_y_max", "speed")
TARGETS = {"violation_pct": 0.5, "time_vs_ref_pct": 0.5, "urban_solve_s": 0.035,
           "long_solve_s": 1.0}


# -- an independent stencil (forward differences, heading-change curvature) ---------------------
def forward_violations(s, x, y, v, t, opm, v_limit) -> dict[str, float]:
    """Limits measured with forward differences: a_x per step both as dv/dt and
    d(v^2)/(2 ds); curvature as the change of chord heading per metre; j_x, j_y per step."""
    ds = np.diff(s)
    dt = np.diff(t)
    ax_t = np.diff(v) / dt
    ax_s = np.diff(v * v) / (2 * ds)
    hd = np.arctan2(np.diff(y), np.diff(x))
    dh = np.angle(np.exp(1j * np.diff(hd)))
    kap = np.zeros(len(s))
    kap[1:-1] = dh / (0.5 * (ds[:-1] + ds[1:]))
    kap[0], kap[-1] = kap[1], kap[-2]
    ay = v * v * kap
    jx = np.diff(ax_t) / (0.5 * (dt[:-1] + dt[1:]))
    jy = np.diff(ay) / dt

    def pct(val, lim):
        return float(100.0 * (np.max(val) / lim - 1.0))

    ax = np.concatenate([ax_t, ax_s])
    return {"a_x_max": pct(ax, opm.a_x_max), "a_x_min": pct(-ax, -opm.a_x_min),
            "a_y_max": pct(np.abs(ay), opm.a_y_max), "j_x_max": pct(np.abs(jx), opm.j_x_max),
            "j_y_max": pct(np.abs(jy), opm.j_y_max),
            "speed": float(100.0 * np.max(v / v_limit - 1.0))}


def measure(prof_cols, opm, v_limit) -> dict[str, float]:
    s, x, y, v, t = prof_cols
    a = check.check_profile(s, x, y, v, t, opm, v_limit=v_limit)
    b = forward_violations(s, x, y, v, t, opm, v_limit)
    return {k: round(max(a[k], b[k]), 4) for k in LIMITS}


# -- toppra ---------------------------------------------------------------------------------------
def toppra_solve(s, kappa, v_cap, opm):
    """Time-optimal along the path with toppra: a_x bounds and v <= sqrt(a_y/|kappa|), v_cap
    (no jerk limits: toppra has none). The path is parameterised by arc length."""
    import toppra as ta
    import toppra.algorithm as algo
    import toppra.constraint as constraint
    vmax = np.minimum(v_cap, np.sqrt(opm.a_y_max / np.maximum(np.abs(kappa), 1e-12)))
    path = ta.SplineInterpolator(s, s.reshape(-1, 1))
    pc_vel = constraint.JointVelocityConstraintVarying(
        lambda q: np.array([[-1.0, 1.0]]) * np.interp(q, s, vmax))
    pc_acc = constraint.JointAccelerationConstraint(
        np.array([[opm.a_x_min, opm.a_x_max]]),
        discretization_scheme=constraint.DiscretizationType.Interpolation)
    inst = algo.TOPPRA([pc_vel, pc_acc], path, gridpoints=s, solver_wrapper="seidel")
    out = inst.compute_parameterization(0.0, 0.0, return_data=True)
    sd = np.asarray(out[1], dtype=float)
    if sd is None or not np.all(np.isfinite(sd)):
        raise RuntimeError("toppra failed")
    return sd


def time_of(s, v):
    return np.concatenate([[0.0], np.cumsum(2 * np.diff(s) / (v[1:] + v[:-1]))])


# -- routes ---------------------------------------------------------------------------------------
def load_routes(which):
    out = {}
    t0 = time.perf_counter()
    if "urban" in which:
        t0 = time.perf_counter()
        r = Route.from_csv(ROOT / "config/routes/urban_block.csv", closed=True)
        out["urban_block"] = (r, 50 * KMH, time.perf_counter() - t0)
    if "rural" in which:
        t0 = time.perf_counter()
        r = Route.from_csv(ROOT / "config/routes/rural_curvy.csv")
        out["rural_curvy"] = (r, 100 * KMH, time.perf_counter() - t0)
    if "long" in which:
        g = routes.long_route(2.0)
        t0 = time.perf_counter()
        r = Route.from_polyline(g["x"], g["y"], g["speed_limit"])
        out["long_20km"] = (r, 100 * KMH, time.perf_counter() - t0)
    return out


def reference_planner(v_max):
    """Every sample of a 0.25 m grid an NLP node (4x finer than ds = 1 m), no margin, no
    refinement, large windows."""
    return VelocityPlanner(PlannerConfig(ds=0.25, v_max=v_max, h_max=0.25, margin=0.0,
                                         window=6000, sizes=(), max_refinements=0,
                                         verify=False, tol=1e-7, max_wall_time=600.0,
                                         overlap_factor=1.5, min_overlap=100.0))


def bench_route(name, route, v_max, opm_names, repeats, with_reference, log):
    planner = VelocityPlanner(PlannerConfig(v_max=v_max))
    ref_planner = reference_planner(v_max) if with_reference else None
    res = {}
    for on in opm_names:
        opm = preset(on)
        log(f"{name} {on}: planner")
        t0 = time.perf_counter()
        prof = planner.plan(route, opm)
        cold = time.perf_counter() - t0
        times, cpu = [], []
        for _ in range(repeats):
            t0, c0 = time.perf_counter(), time.thread_time()
            prof = planner.plan(route, opm)
            times.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
        cols = (prof.s, prof.x, prof.y, prof.v, prof.t)
        viol = measure(cols, opm, prof.speed_limit)
        entry = {
            "travel_time_s": round(prof.travel_time_s, 3),
            "solve_time_median_s": round(statistics.median(times), 4),
            "solve_time_min_s": round(min(times), 4),
            "solve_time_cold_s": round(cold, 4),
            "solve_cpu_median_s": round(statistics.median(cpu), 4),
            "solve_ms_per_km": round(1000 * statistics.median(times) / (prof.length_m / 1000), 2),
            "violation_pct": viol,
            "max_violation_pct": max(viol.values()),
            "nlp_nodes": prof.nodes, "windows": prof.windows, "iterations": prof.iterations,
            "refinements": prof.info.get("refinements", 0), "status": prof.status,
            "samples": len(prof),
        }
        # toppra on the same path (samples at ds = 1 m)
        log(f"{name} {on}: toppra")
        s = prof.s - prof.s[0]
        lim = prof.speed_limit
        tt, tcpu = [], []
        sd = None
        try:
            for _ in range(max(1, repeats)):
                t0, c0 = time.perf_counter(), time.thread_time()
                sd = toppra_solve(s, prof.curvature, lim, opm)
                tt.append(time.perf_counter() - t0)
                tcpu.append(time.thread_time() - c0)
            tv = sd
            ttime = time_of(s, tv)
            tviol = measure((prof.s, prof.x, prof.y, tv, ttime), opm, lim)
            entry["toppra"] = {"travel_time_s": round(float(ttime[-1]), 3),
                               "solve_time_median_s": round(statistics.median(tt), 4),
                               "solve_cpu_median_s": round(statistics.median(tcpu), 4),
                               "violation_pct": tviol}
            entry["vs_toppra"] = {
                "solve_time_ratio": round(statistics.median(times) / statistics.median(tt), 3),
                "solve_cpu_ratio": round(statistics.median(cpu) / statistics.median(tcpu), 3),
                "travel_time_ratio": round(prof.travel_time_s / float(ttime[-1]), 4)}
        except Exception as exc:  # report, do not hide
            entry["toppra"] = {"error": f"{type(exc).__name__}: {exc}"}
        if ref_planner is not None:
            log(f"{name} {on}: reference (0.25 m)")
            t0 = time.perf_counter()
            try:
                ref = ref_planner.plan(route, opm)
                entry["reference"] = {
                    "ds_m": 0.25, "travel_time_s": round(ref.travel_time_s, 3),
                    "solve_time_s": round(time.perf_counter() - t0, 2),
                    "violation_pct": measure((ref.s, ref.x, ref.y, ref.v, ref.t), opm,
                                             ref.speed_limit)}
                entry["time_vs_ref_pct"] = round(
                    100 * (prof.travel_time_s / ref.travel_time_s - 1), 4)
            except Exception as exc:
                entry["reference"] = {"error": f"{type(exc).__name__}: {exc}"}
        res[on] = entry
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--routes", default="urban,rural,long",
                    help="comma-separated subset of urban,rural,long (%(default)s)")
    ap.add_argument("--opm", default=",".join(OPMS), help="OPMs (%(default)s)")
    ap.add_argument("--repeats", type=int, default=5, help="timed solves (%(default)s)")
    ap.add_argument("--quick", action="store_true",
                    help="skip the fine-grid reference on the 20 km route")
    ap.add_argument("--no-reference", action="store_true", help="skip all references")
    ap.add_argument("--verbose", action="store_true", help="progress on stderr")
    args = ap.parse_args(argv)
    logging.getLogger("toppra").setLevel(logging.WARNING)

    def log(msg):
        if args.verbose:
            print(msg, file=sys.stderr, flush=True)

    which = args.routes.split(",")
    opm_names = args.opm.split(",")
    t_all = time.perf_counter()
    doc = {"machine": {"python": platform.python_version(), "cpu": platform.processor() or
                       platform.machine()}, "targets": TARGETS, "routes": {}}
    try:
        import toppra
        from importlib.metadata import version
        doc["toppra_version"] = version("toppra")
        del toppra
    except Exception as exc:
        doc["toppra_version"] = f"unavailable: {exc}"
    for name, (route, v_max, t_smooth) in load_routes(which).items():
        with_ref = not args.no_reference and not (args.quick and name == "long_20km")
        doc["routes"][name] = {
            "length_m": round(route.length, 1), "closed": route.closed,
            "v_max_kmh": round(v_max / KMH, 1), "end": "stop", "ds_m": 1.0,
            "smoothing_time_s": round(t_smooth, 3),
            "max_deviation_m": round(route.max_deviation_m, 4),
            "results": bench_route(name, route, v_max, opm_names, args.repeats, with_ref, log)}
    # summary against the targets
    summary = {}
    for name, r in doc["routes"].items():
        for on, e in r["results"].items():
            key = f"{name}/{on}"
            item = {"violations_ok": e["max_violation_pct"] <= TARGETS["violation_pct"]}
            if "time_vs_ref_pct" in e:
                item["time_vs_ref_ok"] = abs(e["time_vs_ref_pct"]) <= TARGETS["time_vs_ref_pct"]
            if name == "urban_block":
                item["solve_time_ok"] = e["solve_time_median_s"] <= TARGETS["urban_solve_s"]
            if name == "long_20km":
                item["solve_time_ok"] = e["solve_time_median_s"] <= TARGETS["long_solve_s"]
            summary[key] = item
    per_km = {name: {on: e["solve_ms_per_km"] for on, e in r["results"].items()}
              for name, r in doc["routes"].items()}
    doc["summary"] = {"checks": summary, "solve_ms_per_km": per_km,
                      "all_ok": all(all(v.values()) for v in summary.values()),
                      "bench_wall_time_s": round(time.perf_counter() - t_all, 1)}
    print(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
