"""The multi-process closed loop (issue 6): drives of the whole stack, every node a process of
its own (opm_control/tools/closed_loop.py), measured against the ground truth. The nodes run
on mock_vehicle's simulated time in lockstep (the default: the same drive on a loaded machine;
up to 2x real time here), or with --real-time on the wall clock.

    .venv/bin/python bench/closed_loop.py              # table beside the paper's figures
    .venv/bin/python bench/closed_loop.py --json       # one JSON object {"runs": [...]}
    .venv/bin/python bench/closed_loop.py --quick      # the short route only (~2 min)
    .venv/bin/python bench/closed_loop.py --robustness # + IMU noise, heavier car, delay
    .venv/bin/python bench/closed_loop.py --real-time  # every node on the wall clock

Default runs, one after another (~9-10 min in all here on the wall clock, less on simulated
time): the
1.3 km urban block (config/routes/urban_block.csv, open: start to end, no lap) under the
cautious, aggressive and road_test presets, and the first 500 m of rural_curvy.csv under
cautious (the whole 5 km would take 7 min alone). --quick: the 177 m route of the test
(60 m, a 90 degree turn of R 30 m, 60 m) under aggressive and cautious. --robustness adds,
on the urban block under cautious (on the short route under aggressive with --quick): IMU
noise 0.2 m/s^2, a 20 % heavier car (the mock's vehicle_yaml; the controller keeps the
nominal car), and 50 ms extra actuator dead time (mock_vehicle actuator_delay_s; the
controller is not told). A drive that never left the start (a stale-input stop or a disengagement
before the car moved) is tried again (--retries, default 1); its failed attempts are listed.

The paper's figures (Bae et al. 2019): jerk compliance 88.3 % (cautious, OPM #1) and 81.4 %
(aggressive, OPM #2) in simulation, lateral error below 5 cm. Needs root and `ip netns`;
without them it prints why and exits 2.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import random
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from opm_control.tools.closed_loop import (DriveError, Unavailable, Unsupported,  # noqa: E402
                                           run_drive, truncate_route, write_turn_route)
from opm_control.tools.report import (PAPER_INSIDE_PCT, PAPER_LATERAL_M,  # noqa: E402
                                      clean, run_record)

EXTRA = ("outcome", "time_base", "preset", "imu_noise", "mass_factor", "extra_delay", "samples",
         "jerk_compliance_instant_pct", "accel_compliance_estimated_pct", "end_error_m",
         "max_abs_j_x", "max_abs_j_y", "sim_overruns", "sample_gaps", "jerk_violations",
         "wall_s", "attempts", "failed_attempts", "supported", "reason")


def runs(args, work: Path) -> list[dict]:
    short = write_turn_route(work / "turn_177m.csv")
    if args.quick:
        plan = [dict(name="turn177-aggressive", route=short, opm="aggressive"),
                dict(name="turn177-cautious", route=short, opm="cautious")]
        robust = dict(route=short, opm="aggressive", base="turn177-aggressive")
    else:
        rural = truncate_route("rural_curvy.csv", work / "rural_curvy_500m.csv", 500.0)
        plan = [dict(name="urban-cautious", route="urban_block.csv", opm="cautious"),
                dict(name="urban-aggressive", route="urban_block.csv", opm="aggressive"),
                dict(name="urban-road_test", route="urban_block.csv", opm="road_test"),
                dict(name="rural500-cautious", route=rural, opm="cautious")]
        robust = dict(route="urban_block.csv", opm="cautious", base="urban-cautious")
    if args.robustness:
        b = robust.pop("base")
        plan += [dict(robust, name=f"{b}-imu_noise_0.2", imu_noise=0.2),
                 dict(robust, name=f"{b}-mass_x1.2", mass_factor=1.2),
                 dict(robust, name=f"{b}-delay_50ms", extra_delay=0.05)]
    if args.only:
        plan = [p for p in plan if any(o in p["name"] for o in args.only.split(","))]
    return plan


def drive(spec: dict, work: Path, log, retries: int, sim_time: bool = True) -> dict:
    """One run; a drive that never left the start (a stop or a disengagement before the car
    moved: see the report of the attempt) is tried again, up to retries times, and every
    failed attempt is listed in the run's failed_attempts."""
    spec = dict(spec)
    name = spec.pop("name")
    route = spec.pop("route")
    route_name = Path(route).name
    opm = spec.pop("opm")
    failed: list[str] = []
    for attempt in range(retries + 1):
        try:
            res = run_drive(route, opm, timeout_s=400.0, work_dir=work / f"{name}.{attempt}",
                            name=name, log=log, sim_time=sim_time, **spec)
        except Unsupported as exc:
            return {"name": name, "route": route_name, "supported": False, "reason": str(exc),
                    **{k: spec.get(k) for k in ("imu_noise", "mass_factor", "extra_delay")}}
        except DriveError as exc:
            res = {"name": name, "route": route_name, "outcome": f"setup failed: {exc}"[:2000],
                   "departed": False}
        res["route"] = route_name
        res["attempts"] = attempt + 1
        res["failed_attempts"] = list(failed)
        if res.get("departed") or attempt == retries:
            return res
        failed.append(str(res.get("outcome")))
        log(f"[{name}] did not leave the start ({res.get('outcome')}); again")
    return res


def _f(v, fmt: str) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)


def table(results: list[dict]) -> str:
    head = (f"{'run':32} {'outcome':22} {'time s':>13} {'accel %':>8} {'jerk %':>7} "
            f"{'jerk est %':>10} {'paper %':>8} {'lat max cm':>10} {'lat rms cm':>10}")
    lines = [head, "-" * len(head)]
    for r in results:
        if r.get("supported") is False:
            lines.append(f"{r['name']:32} not supported: {r['reason']}")
            continue
        paper = PAPER_INSIDE_PCT.get(r.get("preset", ""), None)
        t = f"{_f(r.get('travel_time_s'), '.1f')}/{_f(r.get('planned_time_s'), '.1f')}"
        lat_max, lat_rms = (100 * r[k] if r.get(k) is not None else None
                            for k in ("lateral_error_max_m", "lateral_error_rms_m"))
        lines.append(
            f"{r['name']:32} {str(r.get('outcome', ''))[:22]:22} {t:>13} "
            f"{_f(r.get('accel_compliance_pct'), '.1f'):>8} "
            f"{_f(r.get('jerk_compliance_pct'), '.1f'):>7} "
            f"{_f(r.get('jerk_compliance_estimated_pct'), '.1f'):>10} "
            f"{_f(paper, '.1f'):>8} "
            f"{_f(lat_max, '.1f'):>10} {_f(lat_rms, '.1f'):>10}")
    lines.append(f"time: travel (departure to rest) / planned. paper: jerk compliance of "
                 f"Bae et al. 2019 (cautious 88.3 %, aggressive 81.4 %), lateral error "
                 f"< {100 * PAPER_LATERAL_M:.0f} cm.")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--quick", action="store_true", help="the 177 m route only")
    ap.add_argument("--real-time", action="store_true",
                    help="every node on the wall clock (default: simulated time, lockstep)")
    ap.add_argument("--robustness", action="store_true",
                    help="add IMU noise 0.2, mass x1.2 and 50 ms delay runs")
    ap.add_argument("--only", help="comma-separated substrings of run names to keep")
    ap.add_argument("--work-dir", help="keep logs and samples here (default: a temp folder)")
    ap.add_argument("--retries", type=int, default=1,
                    help="times a drive that never left the start is tried again (default 1)")
    args = ap.parse_args(argv)
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 100)))
    work = Path(args.work_dir or tempfile.mkdtemp(prefix="opm_closed_loop_"))
    work.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("ROS_LOG_DIR", str(work / "ros_log"))
    log = (lambda m: print(m, file=sys.stderr, flush=True))
    results, t0 = [], time.monotonic()
    try:
        for spec in runs(args, work):
            results.append(drive(spec, work, log, args.retries, not args.real_time))
            r = results[-1]
            log(f"[{r['name']}] {r.get('outcome', r.get('reason', ''))}: jerk "
                f"{_f(r.get('jerk_compliance_pct'), '.1f')} %, lateral max "
                f"{_f(r.get('lateral_error_max_m'), '.3f')} m, "
                f"{time.monotonic() - t0:.0f} s so far")
    except Unavailable as exc:
        print(f"closed loop: network namespaces unavailable: {exc}", file=sys.stderr)
        return 2
    out = [run_record(r, EXTRA) for r in results]
    if args.json:
        print(json.dumps(clean({"runs": out, "wall_s": round(time.monotonic() - t0, 1),
                                 "work_dir": str(work)}), indent=1, default=str))
    else:
        print(table(results))
        print(f"{time.monotonic() - t0:.0f} s; logs and samples in {work}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
