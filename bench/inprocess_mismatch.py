"""The real-road set driven in-process (control/sim.py: planner, controller, estimator, vehicle
model on one simulated clock, no ROS), the car as modelled and the car of issue 12 item 4
(Mismatch.issue12), each with a controller switch on and off: a quick yardstick (a few minutes)
for changes of the control law before the multi-process bench (`bench/closed_loop.py
--mismatch`, ~20 min) judges them. Prints one JSON document; exit 1 when a drive with the
switch on misses item 3's / item 4's goals.

    .venv/bin/python bench/inprocess_mismatch.py                     # adapt_offset on / off
    .venv/bin/python bench/inprocess_mismatch.py --switch lateral.adapt_understeer
    .venv/bin/python bench/inprocess_mismatch.py --only helsinki --jobs 1

Unlike the multi-process stack (whose controller node runs without the car's pedal reports
by default, `use_pedal_feedback`), the in-process car reports its pedal positions to the
estimator, 0 ms late. Each route runs under its manifest's preset; the planner with the
node's jerk_margin and steering limits (config/params.yaml), capped at 130 km/h as
bench/planner.py caps the real-road set (V_MAX). The lateral error is against the
localization (the point the controller is told is the CG, docs/controller.md "What the
lateral goal means with a biased pose").
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

#: the speed cap over the roads' own limits, bench/planner.py's for the real-road set (the
#: planner node's v_max_kmh default is 50 km/h: the motorway routes are planned faster here)
V_MAX = 130.0 / 3.6
#: issue 12 items 3 and 4, the same goals for the car as modelled and the car unlike it
GOALS = {"accel_pct": 99.0, "jerk_pct": 99.0, "lateral_loc_max_cm": 5.0,
         "lateral_loc_rms_cm": 2.0, "travel_vs_plan_pct": 2.0}


def one(job: tuple[str, str, str, bool, str, bool]) -> dict:
    """Drive one route: (name, csv, preset, mismatch, switch, switch value)."""
    from opm_control.control.config import ControllerConfig
    from opm_control.control.sim import SimOptions, simulate
    from opm_control.opm import preset
    from opm_control.planning.route import Route
    from opm_control.planning.velocity import VelocityPlanner, node_planner_config
    from opm_control.vehicle.mismatch import Mismatch
    name, csv, preset_name, closed, mismatch, switch, value = job
    opm = preset(preset_name)
    route = Route.from_csv(csv, closed=closed)
    planner = VelocityPlanner(node_planner_config(v_max=V_MAX))
    prof = planner.plan(route, opm)
    cfg = ControllerConfig.load().with_(**{switch: value})
    t0 = time.perf_counter()
    res = simulate(prof, opm, SimOptions(mismatch=Mismatch.issue12() if mismatch else None),
                   config=cfg)
    m = res.metrics()
    ax = res.a_x
    out = {"route": name, "preset": preset_name, "mismatch": mismatch, switch: value,
           "accel_pct": round(m["accel_pct"], 2), "jerk_pct": round(m["jerk_pct_truth"], 2),
           "lateral_loc_max_cm": round(m["lat_err_loc_max_cm"], 2),
           "lateral_loc_rms_cm": round(m["lat_err_loc_rms_cm"], 2),
           "lateral_truth_max_cm": round(m["lat_err_max_cm"], 2),
           "travel_vs_plan_pct": round(m["travel_time_pct"], 2),
           "samples_below_a_x_min": int((ax < opm.a_x_min).sum()),
           "samples_above_a_x_max": int((ax > opm.a_x_max).sum()),
           "samples_above_a_y_max": int((abs(res.a_y) > opm.a_y_max).sum()),
           "max_abs_j_x": round(m["max_abs_j_x"], 2), "stop_reason": m["stop_reason"],
           "wall_s": round(time.perf_counter() - t0, 1)}
    out["missed"] = [k for k, g in GOALS.items()
                     if (out[k] < g if k in ("accel_pct", "jerk_pct") else out[k] > g)]
    if m["stop_reason"] != "trajectory_end":
        out["missed"].append("stop_reason")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--switch", default="adapt_offset",
                    help="a boolean ControllerConfig field (top-level or 'lateral.x', ...)")
    ap.add_argument("--only", help="comma-separated substrings of route names to keep")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args(argv)
    from opm_control.planning.real_roads import real_road_set
    roads = real_road_set(ROOT / "config/routes/real/routes.yaml")
    if args.only:
        keep = args.only.split(",")
        roads = [r for r in roads if any(k in r.name for k in keep)]
    jobs = [(r.name, str(r.path), r.preset, r.closed, mm, args.switch, val)
            for r in roads for mm in (False, True) for val in (True, False)]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        runs = list(pool.map(one, jobs))
    judged = [r for r in runs if r[args.switch]]
    doc = {"goals": GOALS, "switch": args.switch, "wall_s": round(time.perf_counter() - t0, 1),
           "runs": runs,
           "missed": {f"{r['route']}/{'mismatch' if r['mismatch'] else 'nominal'}": r["missed"]
                      for r in judged if r["missed"]}}
    print(json.dumps(doc, indent=1))
    return 1 if doc["missed"] else 0


if __name__ == "__main__":
    sys.exit(main())
