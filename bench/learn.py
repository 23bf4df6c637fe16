"""Issue 15 item 2: the round trip of "drive like me" (opm_control/learn.py). Drives of the
stack under known OPMs are recorded, learnt from, and the learnt OPM compared with the one
driven. Prints one JSON document; exit 1 on a miss.

    .venv/bin/python bench/learn.py              # ~6 min on 2 cores
    .venv/bin/python bench/learn.py --jobs 1 --only cautious

The drive: three of the shipped routes one after the other, each from rest to rest (a city
street grid, config/routes/real/helsinki_punavuori.csv; a curvy country road,
config/routes/rural_curvy.csv; motorway ramps, config/routes/real/karhula_motorway.csv),
driven in-process (control/sim.py: the planner with the node's jerk_margin and steering
limits, the controller, the estimator, the vehicle model on one simulated clock). The
recording is what the car's IMU gives at 100 Hz: the model's true body accelerations plus
vehicle.yaml's constant bias plus white noise of 0.05 or 0.2 m/s^2 (seeded), the yaw rate
and the speed, as a CSV (t,a_x,a_y,v,yaw_rate) that learn.read_csv reads back.

1. Known OPMs (cautious, aggressive, road_test and two custom ones): each learnt limit
   within 10 % of the OPM driven (accelerations), 15 % (jerks), at both noise levels.
2. A human-like drive: the routes cut into legs of about 400 m, each from rest to rest and
   driven under its own OPM, the true one (cautious, aggressive) times a factor drawn for
   each field and leg from U(0.7, 1.0). The true envelope is what the car really did in
   each manoeuvre the learner found: the true acceleration's peak over it, the true jerk's
   (0.1 s mean, as evaluation.py measures it) largest within 0.5 s of the entry's or exit's
   time; its percentile is learn.yaml's percentile of those. Each learnt interval must
   contain it. (The limits demanded are not the truth here: a manoeuvre often does not
   reach its leg's limit, a short acceleration or a slow curve.)
"""
from __future__ import annotations

import argparse
import json
import math
import pickle
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

ROUTES = (("helsinki_punavuori", "config/routes/real/helsinki_punavuori.csv"),
          ("rural_curvy", "config/routes/rural_curvy.csv"),
          ("karhula_motorway", "config/routes/real/karhula_motorway.csv"))
#: the speed cap over the roads' limits (bench/planner.py's for the real-road set)
V_MAX = 130.0 / 3.6
#: the OPMs driven: the paper's three and two of our own, inside neither
KNOWN = {"cautious": None, "aggressive": None, "road_test": None,
         "custom_brisk": (1.4, -1.6, 2.2, 1.0, 0.9),
         "custom_gentle_lateral": (1.1, -1.3, 1.2, 0.8, 0.5)}
HUMAN = ("cautious", "aggressive")
NOISES = (0.05, 0.2)
LEG_M = 400.0
WANDER = (0.7, 1.0)
TARGETS = {"accel_rel_err_pct": 10.0, "jerk_rel_err_pct": 15.0}
SEED = 15


def _opm(name: str):
    from opm_control.opm import OPM, preset
    values = KNOWN.get(name)
    return preset(name) if values is None else OPM.from_sequence(values)


def _planner():
    from opm_control.planning.velocity import VelocityPlanner, node_planner_config
    return VelocityPlanner(node_planner_config(v_max=V_MAX))


def drive(job: tuple) -> dict:
    """One leg: (x, y, limit, opm values) driven from rest to rest; the 100 Hz truth."""
    from opm_control.control.sim import SimOptions, simulate
    from opm_control.opm import OPM
    from opm_control.planning.route import Route
    x, y, lim, values = job
    opm = OPM.from_sequence(values)
    route = Route.from_polyline(x, y, speed_limit=lim)
    prof = _planner().plan(route, opm)
    res = simulate(prof, opm, SimOptions(record_sensors=True))
    imu = res.imu_100
    t = np.asarray(imu["t"])
    return {"t": t, "a_x": np.asarray(imu["true_a_x"]), "a_y": np.asarray(imu["true_a_y"]),
            "r": np.asarray(imu["r"]), "v": np.interp(t, res.t, res.v),
            "reached_end": res.stop_reason == "trajectory_end", "stop": res.stop_reason}


def legs(length: float | None) -> list[tuple]:
    """The routes' polylines, whole (length None) or cut into legs of about ``length`` m."""
    from opm_control.planning.route import load_route_csv
    out = []
    for _, path in ROUTES:
        x, y, lim = load_route_csv(ROOT / path)
        if length is None:
            out.append((x, y, lim))
            continue
        s = np.concatenate(([0.0], np.cumsum(np.hypot(np.diff(x), np.diff(y)))))
        n = max(1, int(round(s[-1] / length)))
        cuts = [0] + [_straight_cut(x, y, s, c) for c in np.linspace(0.0, s[-1], n + 1)[1:-1]]
        cuts.append(len(x))
        for a, b in zip(cuts[:-1], cuts[1:]):
            out.append((x[a:b + 1], y[a:b + 1], None if lim is None else lim[a:b + 1]))
    return out


def _straight_cut(x, y, s, near: float, reach: float = 80.0, arm: float = 15.0) -> int:
    """The polyline point within ``reach`` m of ``near`` where the road is straightest (the
    least heading change over ``arm`` m on either side): a leg must not start or end in a
    corner (the route conditioning needs room on either side to round it)."""
    heading = np.unwrap(np.arctan2(np.diff(y), np.diff(x)))
    best, best_turn = None, math.inf
    for i in np.flatnonzero(np.abs(s - near) <= reach):
        lo = int(np.searchsorted(s, s[i] - arm))
        hi = min(int(np.searchsorted(s, s[i] + arm)), heading.size - 1)
        if lo < 1 or hi <= lo:
            continue
        turn = float(np.ptp(heading[lo:hi + 1]))
        if turn < best_turn:
            best, best_turn = int(i), turn
    return best if best is not None else int(np.searchsorted(s, near))


def concatenate(parts: list[dict]) -> dict:
    """The legs one after the other in time (each starts and ends at rest)."""
    out = {k: [] for k in ("t", "a_x", "a_y", "r", "v", "leg")}
    t0 = 0.0
    for i, p in enumerate(parts):
        out["t"].append(p["t"] + t0)
        t0 = out["t"][-1][-1] + 0.01
        for k in ("a_x", "a_y", "r", "v"):
            out[k].append(p[k])
        out["leg"].append(np.full(p["t"].size, i))
    return {k: np.concatenate(v) for k, v in out.items()}


def recording(truth: dict, noise: float, seed: int):
    """The IMU of the drive: truth + vehicle.yaml's bias + white noise."""
    from opm_control.learn import Recording
    from opm_control.vehicle.params import VehicleParams
    imu = VehicleParams.load().sensors.imu
    rng = np.random.default_rng(seed)
    n = truth["t"].size
    return Recording(truth["t"], truth["a_x"] + imu.accel_bias_x + noise * rng.standard_normal(n),
                     truth["a_y"] + imu.accel_bias_y + noise * rng.standard_normal(n),
                     truth["v"], truth["r"], source=f"bench drive, IMU noise {noise:g} m/s^2")


#: the true jerk of a learnt jerk event: the largest within this many s of the event's time
JERK_REACH_S = 0.5


def _mean_jerk(t: np.ndarray, a: np.ndarray, span: float = 0.1) -> np.ndarray:
    """The true jerk as the project measures it: the acceleration's change over a centred
    ``span`` s (evaluation.py's 0.1 s mean jerk)."""
    k = max(1, int(round(span / 2.0 / float(np.median(np.diff(t))))))
    j = np.zeros_like(a)
    j[k:-k] = (a[2 * k:] - a[:-2 * k]) / (t[2 * k:] - t[:-2 * k])
    return j


def _rel(learnt, true) -> float:
    return 100.0 * (abs(learnt) / abs(true) - 1.0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--only", default="", help="comma-separated OPM names (known and human)")
    ap.add_argument("--save-csv", default="", help="folder: write each recording's CSV there")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a learn.yaml setting for this run (repeatable)")
    ap.add_argument("--cache", default="", help="folder: keep the drives there and reuse them "
                    "(to try learn.yaml's settings on the same drives; delete it after a "
                    "change of the stack)")
    args = ap.parse_args(argv)
    from opm_control.learn import LearnConfig, LearnError, learn, write_csv
    from opm_control.opm import FIELDS
    cfg = LearnConfig.load()
    for item in args.set:
        key, _, value = item.partition("=")
        cfg = replace(cfg, **{key: type(getattr(cfg, key))(value)})
    only = {s for s in args.only.split(",") if s}
    known = [k for k in KNOWN if not only or k in only]
    human = [h for h in HUMAN if not only or h in only]
    started = time.perf_counter()
    whole = legs(None)
    cut = legs(LEG_M)
    rng = np.random.default_rng(SEED)
    wander = {h: rng.uniform(*WANDER, size=(len(cut), len(FIELDS))) for h in HUMAN}
    jobs = {("known", k, i): (*whole[i], _opm(k).as_tuple())
            for k in known for i in range(len(whole))}
    for h in human:
        base = np.array(_opm(h).as_tuple())
        for i, leg in enumerate(cut):
            jobs[("human", h, i)] = (*leg, tuple(base * wander[h][i]))
    cache = Path(args.cache) / "drives.pkl" if args.cache else None
    results = pickle.loads(cache.read_bytes()) if cache and cache.is_file() else {}
    todo = {k: v for k, v in jobs.items() if k not in results}
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        results.update(zip(todo, pool.map(drive, todo.values())))
    if cache:
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_bytes(pickle.dumps(results))
    sim_s = time.perf_counter() - started

    out: dict = {"targets": TARGETS, "settings": dict(s.split("=", 1) for s in args.set),
                 "percentile": cfg.percentile,
                 "confidence": cfg.confidence, "routes": [r for r, _ in ROUTES],
                 "noises_mps2": list(NOISES), "known": {}, "human": {}, "missed": []}
    save = Path(args.save_csv) if args.save_csv else None
    if save:
        save.mkdir(parents=True, exist_ok=True)

    def run(kind, name, n_parts, check):
        parts = [results[(kind, name, i)] for i in range(n_parts)]
        truth = concatenate(parts)
        entry = {"duration_s": round(float(truth["t"][-1]), 1),
                 "legs": n_parts, "legs_not_at_end": [i for i, p in enumerate(parts)
                                                      if not p["reached_end"]]}
        for j, noise in enumerate(NOISES):
            rec = recording(truth, noise, SEED + 97 * j)
            if save:
                write_csv(save / f"{kind}_{name}_{noise:g}.csv", rec)
            key = f"noise_{noise:g}"
            try:
                res = learn(rec, cfg)
            except LearnError as exc:
                entry[key] = {"refused": str(exc)}
                out["missed"].append(f"{kind}/{name}/{key}: refused: {exc}")
                continue
            entry[key] = check(res, truth, key)
            entry[key]["closest_style"] = res.style
            entry[key]["noise_estimated_mps2"] = [round(res.estimate.noise_x, 4),
                                                  round(res.estimate.noise_y, 4)]
        return entry

    def check_known(name):
        opm = _opm(name)

        def check(res, truth, key):
            e = {"true": opm.as_dict(), "learnt": res.opm.as_dict(), "rel_err_pct": {},
                 "intervals": {f: [round(v, 4) for v in res.limits[f].interval]
                               for f in FIELDS},
                 "events": {f: res.limits[f].events for f in FIELDS}}
            for f in FIELDS:
                err = _rel(getattr(res.opm, f), getattr(opm, f))
                e["rel_err_pct"][f] = round(err, 2)
                lim = TARGETS["jerk_rel_err_pct" if f.startswith("j_") else "accel_rel_err_pct"]
                if abs(err) > lim:
                    out["missed"].append(f"known/{name}/{key}: {f} {err:+.1f} % (at most "
                                         f"{lim:g} %)")
            return e
        return check

    def check_human(name):
        def check(res, truth, key):
            e = {"true_percentile": {}, "learnt": {}, "interval": {}, "contains": {},
                 "events": {}}
            t = truth["t"]
            jerk = {"j_x_max": _mean_jerk(t, truth["a_x"]), "j_y_max": _mean_jerk(t, truth["a_y"])}
            for f in FIELDS:
                peaks = []
                for ev in res.events[f]:
                    if f in jerk:    # the true jerk's largest magnitude near the learnt peak
                        w = (t >= ev.t - JERK_REACH_S) & (t <= ev.t + JERK_REACH_S)
                        peaks.append(float(np.max(np.abs(jerk[f][w]))))
                    else:            # the true acceleration's peak over the manoeuvre
                        w = (t >= ev.start_s) & (t <= ev.end_s)
                        sig = {"a_x_max": truth["a_x"], "a_x_min": -truth["a_x"],
                               "a_y_max": np.abs(truth["a_y"])}[f]
                        peaks.append(float(np.max(sig[w])))
                true_p = float(np.percentile(peaks, cfg.percentile))
                sign = -1.0 if f == "a_x_min" else 1.0
                lo, hi = sorted(abs(v) for v in res.limits[f].interval)
                inside = lo <= true_p <= hi
                e["true_percentile"][f] = round(sign * true_p, 4)
                e["learnt"][f] = round(getattr(res.opm, f), 4)
                e["interval"][f] = [round(v, 4) for v in res.limits[f].interval]
                e["contains"][f] = inside
                e["events"][f] = res.limits[f].events
                if not inside:
                    out["missed"].append(f"human/{name}/{key}: {f} interval "
                                         f"[{sign * lo:.3f}, {sign * hi:.3f}] misses the true "
                                         f"percentile {sign * true_p:.3f}")
            return e
        return check

    for k in known:
        out["known"][k] = run("known", k, len(whole), check_known(k))
    for h in human:
        out["human"][h] = run("human", h, len(cut), check_human(h))
    out["sim_wall_s"] = round(sim_s, 1)
    out["bench_wall_s"] = round(time.perf_counter() - started, 1)
    out["all_ok"] = not out["missed"]
    print(json.dumps(out, indent=1))
    return 0 if out["all_ok"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
