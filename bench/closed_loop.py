"""The multi-process closed loop (issue 6): drives of the whole stack, every node a process of
its own (opm_control/tools/closed_loop.py), measured against the ground truth. The nodes run
on mock_vehicle's simulated time in lockstep (the default: the same drive on a loaded machine,
as fast as the CPU allows), or with --real-time on the wall clock.

    .venv/bin/python bench/closed_loop.py              # table beside the paper's figures
    .venv/bin/python bench/closed_loop.py --json       # one JSON object {"runs": [...]}
    .venv/bin/python bench/closed_loop.py --quick      # the short route only (~2 min)
    .venv/bin/python bench/closed_loop.py --robustness # + IMU noise, heavier car, delay
    .venv/bin/python bench/closed_loop.py --full       # the whole 5 km rural route
    .venv/bin/python bench/closed_loop.py --real-time  # every node on the wall clock
    .venv/bin/python bench/closed_loop.py --real-roads # the real-road set + synthetic, targets
    .venv/bin/python bench/closed_loop.py --mismatch   # the same with a car unlike its model
    .venv/bin/python bench/closed_loop.py --record out/bench   # + each drive's figures, MCAP

Default runs: the 1.3 km urban block (config/routes/urban_block.csv, open: start to end, no
lap) and the first --rural-m (default 2000) m of the curvy rural road (rural_curvy.csv, up to
80 km/h; --full: all of its 5 km), each under the cautious, aggressive and road_test presets.
--quick: the 177 m route of the test (60 m, a 90 degree turn of R 30 m, 60 m) under
aggressive and cautious. --robustness adds, on the urban block under cautious (on the short
route under aggressive with --quick): IMU noise 0.2 m/s^2 (the default runs have the
configured 0.05), a 20 % heavier car (the mock's vehicle_yaml; the controller keeps the
nominal car), and 50 ms extra actuator dead time (mock_vehicle actuator_delay_s; the
controller is not told). A drive that never left the start (a stale-input stop or a
disengagement before the car moved) is tried again (--retries, default 1); its failed
attempts are listed.

--real-time: every node on the wall clock, the real loops and deadlines (mock_vehicle,
can_bridge and controller SCHED_FIFO, docs/architecture.md "Timing"). The table then has the
loops' timing beside the compliance, from the nodes' own records over the engaged drive: the
controller's step (compute time) p99, the age of the newest command at the bridge's 100 Hz
ticks p99 and max, the missed deadlines (ticks whose command is older than the safety
layer's command_timeout_s, 100 ms), the CAN send jitter p99 (|tick interval - 10 ms|) and the
worst controller period. It exits 1 when a run misses a goal (GOALS of
opm_control/tools/closed_loop.py: accel and jerk compliance >= 99 %, lateral error <= 5 cm,
travel within 2 % of the plan, no missed deadline, at rest at the end); the misses are in
each run's "goal_misses". --load N runs N CPU-bound busy loops beside the drives (each a
process in a session of its own at the caller's priority, as an unrelated job would be); the
CPU seconds each got are printed, and in the JSON's "load".

Drives run --jobs at a time (default 2, one per core here), each in a process, a DDS domain
and a network of its own (as root a network namespace, else udp_loopback with a channel of the
domain's: opm_control/tools/network.py; not vcan0 with --jobs above 1, which drives side by
side would share): on simulated time the lockstep makes a drive's result independent of
how busy the machine is, so running them side by side changes the wall time, not the figures.

--real-roads (issue 12, item 3): every route of the real-road set (config/routes/real/routes.yaml,
opm_control.planning.real_roads), each under its manifest's preset, and, beside them, the
synthetic urban block and the first --rural-m of the rural road under --presets (default
aggressive). --mismatch (item
4): the same set, each drive with the car unlike the controller's model of
vehicle/mismatch.py's Mismatch.issue12() (cornering stiffness front -20 %, rear +20 %, every
actuator lag x1.5, drag and rolling resistance x1.5, mass +20 %, tyre friction 0.7, the pose
50 ms late with a slowly turning 10 cm bias; mock_vehicle's mismatch_* and pose_* parameters;
the controller is not told). Both judge every drive against the targets (TARGETS: at rest at
the end, accel and jerk compliance >= 99 %, lateral error <= 5 cm max and 2 cm RMS against the
planned path, travel time within 2 % of the plan), print them beside the figures and exit 1
when one is missed. With the biased pose the lateral error against the truth cannot be below
the bias's lateral component, which nothing on board can observe: the lateral error against
the localization (the true CG plus the bias, the point the controller is told it is at) is
given beside it (lateral_error_loc_*), and the targets are judged on that one (docs/controller.md).
A route object's per-corner report (Route.corners or Route.info["corners"], the rounding of
sharp corners) is printed apart.

The paper's figures (Bae et al. 2019, simulation): 88.3 % (cautious, OPM #1) and 81.4 %
(aggressive, OPM #2) of the samples inside the OPM's acceleration box (the paper's only
compliance figure: it did not measure jerk), lateral error below 5 cm; the table puts them
beside the accel column, as "paper accel %". Where no network can be had
(OPM_DRIVE_NETWORK names one that does not work here) it prints why and exits 2.
"""
from __future__ import annotations

import argparse
import concurrent.futures
import json
import math
import multiprocessing
import os
import random
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from opm_control.tools.closed_loop import (TIMING_KEYS, TRUTH_CSV, DriveError,  # noqa: E402
                                           Unavailable, Unsupported, _route_path,
                                           goal_misses, run_drive, truncate_route,
                                           write_turn_route)
from opm_control.tools.report import (PAPER_INSIDE_PCT, PAPER_LATERAL_M,  # noqa: E402
                                      clean, run_record)
from opm_control.planning.errors import PlanningError  # noqa: E402
from opm_control.ros.params import defaults  # noqa: E402
from opm_control.vehicle.mismatch import Mismatch  # noqa: E402

EXTRA = ("outcome", "figures", "mcap", "time_base", "preset", "imu_noise", "mass_factor",
         "extra_delay", "samples",
         "jerk_compliance_instant_pct", "accel_compliance_estimated_pct", "end_error_m",
         "max_abs_j_x", "max_abs_j_y", "sim_overruns", "sample_gaps", "samples_missing_accel",
         "samples_missing_jerk", "record", "jerk_violations",
         "wall_s", "attempts", "failed_attempts", "supported", "reason", "reached_end",
         "travel_vs_plan_pct", "lateral_error_loc_max_m", "lateral_error_loc_rms_m",
         "mismatch", "corners", "targets_missed", "goal_misses", *TIMING_KEYS)
#: Issue 12's targets of a drive (items 3 and 4).
TARGETS = {"accel_compliance_pct": 99.0, "jerk_compliance_pct": 99.0,
           "lateral_error_max_m": 0.05, "lateral_error_rms_m": 0.02, "travel_vs_plan_pct": 2.0}
#: The mock's parameters of a car unlike its model (mock_vehicle, docs/nodes.md).
MISMATCH_PARAMS = ("mass", "cornering_front", "cornering_rear", "steering_lag",
                   "powertrain_lag", "brake_lag", "drag", "rolling")
#: A bench drive plans once and never replans: the planner builds the one NLP size it needs
#: (its default, all 24 up front for replans without a build, is ~3 s of CPU per drive).
NODE_PARAMS = {"planner": {"prebuild_nlps": "false"}}
#: The paper's OPM #1 and #2 and its road test.
PRESETS = ("cautious", "aggressive", "road_test")
#: Simulated seconds per wall-clock second at most (the lockstep holds it to what the CPU
#: gives): no cap to speak of, a bench drive has no wall-clock event to keep pace with.
REAL_TIME_FACTOR = 20.0


def real_road_routes() -> list[tuple[str, Path, str]]:
    """(name, csv path, preset) of the real-road set (opm_control.planning.real_roads)."""
    from opm_control.planning.real_roads import real_road_set
    return [(r.name, r.path, r.preset) for r in real_road_set()]


def mismatch_node_params(m: Mismatch) -> dict:
    """mock_vehicle's parameters for a Mismatch (floats keep a decimal point: ROS types)."""
    p = {f"mismatch_{k}": float(getattr(m, k)) for k in MISMATCH_PARAMS}
    p.update(mismatch_tyre_friction=float(m.tyre_friction or 0.0),
             pose_delay_s=float(m.pose_delay_s), pose_bias_m=float(m.pose_bias_m),
             pose_bias_period_s=float(m.pose_bias_period_s), pose_bias_seed=int(m.pose_bias_seed))
    return p


def issue12_runs(args, work: Path) -> list[dict]:
    """The real-road set and the synthetic routes beside it, under --presets; with
    --mismatch every drive with the car of Mismatch.issue12()."""
    tag = f"rural{args.rural_m:.0f}"
    rural = truncate_route("rural_curvy.csv", work / f"rural_curvy_{args.rural_m:.0f}m.csv",
                           args.rural_m)
    presets = [p.strip() for p in args.presets.split(",") if p.strip()]
    where = [(name, str(path), [preset]) for name, path, preset in real_road_routes()]
    where += [("urban", "urban_block.csv", presets), (tag, str(rural), presets)]
    plan = []
    for name, route, opms in where:
        for opm in opms:
            spec = dict(name=f"{name}-{opm}", route=route, opm=opm)
            if args.mismatch:
                spec["name"] += "-mismatch"
                spec["mismatch"] = Mismatch.issue12(seed=len(plan))
            plan.append(spec)
    return plan


def runs(args, work: Path) -> list[dict]:
    if args.real_roads or args.mismatch:
        plan = issue12_runs(args, work)
        if args.only:
            plan = [p for p in plan if any(o in p["name"] for o in args.only.split(","))]
        return plan
    short = write_turn_route(work / "turn_177m.csv")
    if args.quick:
        plan = [dict(name="turn177-aggressive", route=short, opm="aggressive"),
                dict(name="turn177-cautious", route=short, opm="cautious")]
        robust = dict(route=short, opm="aggressive", base="turn177-aggressive")
    else:
        if args.full:
            rural, tag = "rural_curvy.csv", "rural"
        else:
            tag = f"rural{args.rural_m:.0f}"
            rural = truncate_route("rural_curvy.csv", work / f"rural_curvy_{args.rural_m:.0f}m.csv",
                                   args.rural_m)
        plan = [dict(name=f"{where}-{opm}", route=route, opm=opm)
                for where, route in (("urban", "urban_block.csv"), (tag, rural))
                for opm in PRESETS]
        robust = dict(route="urban_block.csv", opm="cautious", base="urban-cautious")
    if args.robustness:
        b = robust.pop("base")
        plan += [dict(robust, name=f"{b}-imu_noise_0.2", imu_noise=0.2),
                 dict(robust, name=f"{b}-mass_x1.2", mass_factor=1.2),
                 dict(robust, name=f"{b}-delay_50ms", extra_delay=0.05)]
    if args.only:
        plan = [p for p in plan if any(o in p["name"] for o in args.only.split(","))]
    return plan


def _log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _domain(base: int, i: int) -> int:
    """The DDS domain of drive i: distinct for every drive of the run, within 1..100."""
    return 1 + (base - 1 + i) % 100


def _worker_init() -> None:
    """A worker ends its drive (SIGINT: run_drive stops its nodes) when the bench dies."""
    import ctypes
    import signal
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGINT)    # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def drive(spec: dict, work: Path, log, retries: int, sim_time: bool = True,
          domain_id: int | None = None, record: Path | None = None,
          pedal_feedback: bool | None = None) -> dict:
    """One run; a drive that never left the start (a stop or a disengagement before the car
    moved: see the report of the attempt) is tried again, up to retries times, and every
    failed attempt is listed in the run's failed_attempts. record: the drive's figures
    (tools/plots.py) go to record/<name>/."""
    if domain_id is not None:
        # a DDS domain of its own: drives side by side are in network namespaces of their
        # own, but Fast DDS's shared-memory transport is not (its ports live in /dev/shm and
        # are numbered by domain): in one domain, one drive's recorder got the other's samples
        os.environ["ROS_DOMAIN_ID"] = str(domain_id)
    spec = dict(spec)
    name = spec.pop("name")
    route = spec.pop("route")
    route_name = Path(route).name
    opm = spec.pop("opm")
    mismatch = spec.pop("mismatch", None)
    node_params = dict(NODE_PARAMS)
    if mismatch is not None:
        node_params["mock_vehicle"] = mismatch_node_params(mismatch)
    if pedal_feedback is not None:     # else the node's default (config/params.yaml)
        node_params["controller"] = {"use_pedal_feedback": "true" if pedal_feedback else "false"}
    failed: list[str] = []
    for attempt in range(retries + 1):
        try:
            res = run_drive(route, opm, timeout_s=3600.0, work_dir=work / f"{name}.{attempt}",
                            name=name, log=log, sim_time=sim_time,
                            real_time_factor=REAL_TIME_FACTOR, node_params=node_params,
                            preload=True, mcap=record is not None, **spec)
        except Unsupported as exc:
            return {"name": name, "route": route_name, "supported": False, "reason": str(exc),
                    **{k: spec.get(k) for k in ("imu_noise", "mass_factor", "extra_delay")}}
        except (DriveError, PlanningError) as exc:
            # (a route the planner's conditioning refuses fails in run_drive's set-up)
            res = {"name": name, "route": route_name, "outcome": f"setup failed: {exc}"[:2000],
                   "departed": False}
        res["route"] = route_name
        if mismatch is not None:
            res["mismatch"] = mismatch.as_dict()
        issue12_figures(res, Path(route))
        res["attempts"] = attempt + 1
        res["failed_attempts"] = list(failed)
        if res.get("departed") or attempt == retries:
            if record is not None:
                res["figures"] = figures(res, opm, record / name)
                mcap = Path((res.get("mcap") or {}).get("file", "") or "/nonexistent")
                if mcap.is_file():     # (the work folder may be a temporary one)
                    (record / name).mkdir(parents=True, exist_ok=True)
                    res["mcap"]["file"] = str(shutil.move(mcap, record / name / mcap.name))
            return res
        failed.append(str(res.get("outcome")))
        log(f"[{name}] did not leave the start ({res.get('outcome')}); again")
    return res


def figures(res: dict, opm, out: Path) -> list[str]:
    """The G-G diagram and the drive along the route (tools/plots.py, PNG and SVG) of a
    drive's samples into out; [] when the drive left none."""
    samples = Path(res.get("work_dir", "") or ".") / "samples.npz"
    if not samples.is_file():
        return []
    import numpy as np
    from opm_control.tools.closed_loop import _resolve_opm
    from opm_control.tools.plots import write_drive_figures
    the_opm, label = _resolve_opm(opm)
    return [str(p) for p in write_drive_figures(out, dict(np.load(samples)), [the_opm],
                                                [label], title=res["name"])]


def corner_report(route_path: Path):
    """The route object's per-corner report (the rounding of sharp corners), if it has one."""
    try:
        from opm_control.planning import Route
        from opm_control.planning.vehicle_limits import planner_parameters, steering_limits
        cfg = planner_parameters()        # as the planner node conditions the route
        r = Route.from_csv(_route_path(route_path), max_curvature=steering_limits(
            planner=cfg).max_curvature, max_corner_deviation=float(cfg["max_corner_deviation_m"]))
    except Exception as exc:      # a route the planner refuses shows in the drive itself
        return f"route not loaded: {exc}"
    corners = getattr(r, "corners", None)
    return clean(json.loads(json.dumps(list(corners or ()), default=lambda o: getattr(
        o, "__dict__", str(o)))))


def issue12_figures(res: dict, route_path: Path) -> None:
    """Travel vs plan, the lateral error against the (biased) localization, the corners, and
    the targets missed (TARGETS), into res."""
    t, tp = res.get("travel_time_s"), res.get("planned_time_s")
    if t is not None and tp and not math.isnan(t):
        res["travel_vs_plan_pct"] = 100.0 * (t / tp - 1.0)
    work = Path(res.get("work_dir", "") or ".")
    ser = None
    if (work / "samples.npz").is_file():
        import numpy as np
        ser = dict(np.load(work / "samples.npz"))
    truth = work / TRUTH_CSV
    res["lateral_error_loc_max_m"] = res.get("lateral_error_max_m")
    res["lateral_error_loc_rms_m"] = res.get("lateral_error_rms_m")
    if ser is not None and res.get("mismatch") and truth.is_file():
        import numpy as np
        tr = np.loadtxt(truth, delimiter=",", skiprows=1, ndmin=2)
        if tr.shape[1] >= 13 and len(ser["stamp"]) > 2:
            k = np.clip(np.searchsorted(tr[:, 0], ser["stamp"] - 1e-6), 0, len(tr) - 1)
            bx, by = tr[k, 11], tr[k, 12]
            # the left normal of the path at each sample from the direction of motion: the
            # biased point's offset is e_y + b . n (to within b e_psi, a few mm)
            hx, hy = np.gradient(ser["x"]), np.gradient(ser["y"])
            nrm = np.maximum(np.hypot(hx, hy), 1e-9)
            e_loc = ser["e_y"] + (-hy * bx + hx * by) / nrm
            i0, i1 = int(ser["i0"]), int(ser["i1"])
            w = e_loc[i0:i1 + 1]
            res["lateral_error_loc_max_m"] = float(np.max(np.abs(w)))
            res["lateral_error_loc_rms_m"] = float(np.sqrt(np.mean(w ** 2)))
    res["corners"] = corner_report(route_path)
    missed = []
    if not res.get("reached_end"):
        missed.append("rest at the end")
    judged = dict(res)
    if res.get("mismatch"):
        judged["lateral_error_max_m"] = res.get("lateral_error_loc_max_m")
        judged["lateral_error_rms_m"] = res.get("lateral_error_loc_rms_m")
    for key, lim in TARGETS.items():
        v = judged.get(key)
        low = key.endswith("_pct") and "compliance" in key
        if v is None or (isinstance(v, float) and math.isnan(v)) or \
                (v < lim if low else abs(v) > lim):
            missed.append(f"{key} {v if v is None else round(v, 4)} (target "
                          f"{'>=' if low else '<='} {lim})")
    res["targets_missed"] = missed


def targets_table(results: list[dict]) -> str:
    head = (f"{'run':40} {'rest':>5} {'accel %':>8} {'jerk %':>7} {'lat max/rms cm':>15} "
            f"{'loc max/rms cm':>15} {'travel %':>9}  missed")
    lines = [head, "-" * len(head),
             f"{'targets':40} {'yes':>5} {'>=99':>8} {'>=99':>7} {'<=5 / <=2':>15} "
             f"{'(mismatch)':>15} {'<=2':>9}"]
    for r in results:
        if r.get("supported") is False:
            continue
        cm = lambda k: _f(None if r.get(k) is None else 100 * r[k], '.1f')  # noqa: E731
        lines.append(
            f"{r['name']:40} {'yes' if r.get('reached_end') else 'no':>5} "
            f"{_f(r.get('accel_compliance_pct'), '.2f'):>8} "
            f"{_f(r.get('jerk_compliance_pct'), '.2f'):>7} "
            f"{cm('lateral_error_max_m') + ' / ' + cm('lateral_error_rms_m'):>15} "
            f"{cm('lateral_error_loc_max_m') + ' / ' + cm('lateral_error_loc_rms_m'):>15} "
            f"{_f(r.get('travel_vs_plan_pct'), '+.2f'):>9}  "
            f"{'; '.join(r.get('targets_missed') or []) or '-'}")
        if r.get("corners"):
            lines.append(f"{'':40} corners: {json.dumps(r['corners'])[:300]}")
    return "\n".join(lines)


def _f(v, fmt: str) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)


def table(results: list[dict], timing: bool = False) -> str:
    head = (f"{'run':32} {'outcome':22} {'time s':>13} {'accel %':>8} {'paper accel %':>13} "
            f"{'jerk %':>7} {'jerk est %':>10} {'lat max cm':>10} {'lat rms cm':>10}")
    if timing:
        head += (f" {'step p99 ms':>11} {'cmd age p99/max ms':>18} {'missed':>6} "
                 f"{'CAN jit p99 ms':>14} {'ctl period max ms':>17}")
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
            f"{_f(paper, '.1f'):>13} "
            f"{_f(r.get('jerk_compliance_pct'), '.1f'):>7} "
            f"{_f(r.get('jerk_compliance_estimated_pct'), '.1f'):>10} "
            f"{_f(lat_max, '.1f'):>10} {_f(lat_rms, '.1f'):>10}"
            + (_timing_cells(r) if timing else ""))
    lines.append(f"time: travel (departure to rest) / planned. paper accel %: Bae et al. "
                 f"2019's share of samples inside the OPM's acceleration box in simulation "
                 f"(it did not measure jerk); its lateral error < "
                 f"{100 * PAPER_LATERAL_M:.0f} cm.")
    if timing:
        lines.append("timing (engaged, from the nodes' records): controller step compute "
                     "time p99; command age at the bridge's ticks p99/max; missed: ticks "
                     "past the 100 ms command deadline; CAN send jitter p99; the worst "
                     "controller period (50 Hz: 20 ms).")
    return "\n".join(lines)


def _timing_cells(r: dict) -> str:
    step = r.get("controller_step_us_p99")
    age = f"{_f(r.get('command_age_ms_p99'), '.1f')}/{_f(r.get('command_age_ms_max'), '.1f')}"
    return (f" {_f(step / 1e3 if step is not None else None, '.2f'):>11} {age:>18} "
            f"{_f(r.get('command_deadline_misses'), 'd'):>6} "
            f"{_f(r.get('can_jitter_ms_p99'), '.2f'):>14} "
            f"{_f(r.get('controller_period_ms_max'), '.1f'):>17}")


class BusyLoad:
    """n CPU-bound processes beside the drives (--load): each a Python busy loop at the
    caller's priority, in a session of its own (an autogroup of its own, as an unrelated job
    on the machine), for the whole bench. figures(): the CPU seconds each got, from /proc, so
    that the output shows the load was there and how much of a core it took."""

    def __init__(self, n: int):
        self.n = n
        self._procs: list[subprocess.Popen] = []
        self._t0 = 0.0

    #: the loop; it dies with the bench (PR_SET_PDEATHSIG, SIGKILL: a session of its own
    #: does not get the terminal's signals, and a killed bench runs no __exit__)
    LOOP = "import ctypes, signal; ctypes.CDLL(None).prctl(1, signal.SIGKILL)\nwhile True: pass"

    def __enter__(self) -> "BusyLoad":
        self._t0 = time.monotonic()
        try:
            for _ in range(self.n):
                self._procs.append(subprocess.Popen([sys.executable, "-c", self.LOOP],
                                                    start_new_session=True))
        except BaseException:
            self.__exit__()
            raise
        return self

    def figures(self) -> dict:
        tick = os.sysconf("SC_CLK_TCK")
        wall = time.monotonic() - self._t0
        cpu = []
        for p in self._procs:
            try:
                # /proc/PID/stat: fields 14 and 15 (utime, stime) after the ")" of the name
                fields = Path(f"/proc/{p.pid}/stat").read_text().rsplit(")", 1)[1].split()
                cpu.append(round((int(fields[11]) + int(fields[12])) / tick, 1))
            except (OSError, IndexError, ValueError):
                cpu.append(None)
        return {"busy_loops": self.n, "wall_s": round(wall, 1), "busy_cpu_s": cpu,
                "busy_core_share": [round(c / wall, 3) if c is not None and wall > 0
                                    else None for c in cpu]}

    def __exit__(self, *exc) -> None:
        for p in self._procs:
            p.kill()
            p.wait()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--quick", action="store_true", help="the 177 m route only")
    ap.add_argument("--real-time", action="store_true",
                    help="every node on the wall clock (default: simulated time, lockstep)")
    ap.add_argument("--robustness", action="store_true",
                    help="add IMU noise 0.2, mass x1.2 and 50 ms delay runs")
    ap.add_argument("--full", action="store_true",
                    help="the whole 5 km rural route (default: its first --rural-m)")
    ap.add_argument("--rural-m", type=float, default=2000.0,
                    help="metres of the rural route driven without --full (default 2000)")
    ap.add_argument("--jobs", type=int, default=2,
                    help="drives at a time, each in processes of its own (default 2)")
    ap.add_argument("--only", help="comma-separated substrings of run names to keep")
    ap.add_argument("--work-dir", help="keep logs and samples here (default: a temp folder)")
    ap.add_argument("--real-roads", action="store_true",
                    help="the real-road set beside the synthetic routes, judged on the targets")
    ap.add_argument("--mismatch", action="store_true",
                    help="the same set with a car unlike the controller's model (issue 12)")
    ap.add_argument("--presets", default="aggressive",
                    help="comma-separated presets of the synthetic routes with --real-roads / "
                         "--mismatch (default aggressive; a real road: its manifest's)")
    ap.add_argument("--record", metavar="DIR",
                    help="write each drive's figures (G-G diagram, the drive along the "
                         "route; PNG and SVG) and its MCAP recording (drive.mcap: every "
                         "topic, the CAN frames) to DIR/<run name>/")
    ap.add_argument("--load", type=int, default=0, metavar="N",
                    help="N CPU-bound busy loops beside the drives for the whole bench "
                         "(issue 18: 'with one CPU-bound process beside it'); their CPU "
                         "seconds are in the output's \"load\"")
    ap.add_argument("--pedal-feedback", action=argparse.BooleanOptionalAction, default=None,
                    help="the controller with (or, --no-pedal-feedback, without) "
                         "use_pedal_feedback: the car's pedal positions to its estimator and "
                         "its longitudinal law, from which alone the map offset and the "
                         "pedals' lags are learnt (default: the node's, config/params.yaml)")
    ap.add_argument("--retries", type=int, default=1,
                    help="times a drive that never left the start is tried again (default 1)")
    args = ap.parse_args(argv)
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 100)))
    if args.jobs > 1 and os.geteuid() != 0:
        # vcan0 is one bus for the host: drives side by side each on a bus of their own
        os.environ.setdefault("OPM_DRIVE_NETWORK", "udp_loopback")
    work = Path(args.work_dir or tempfile.mkdtemp(prefix="opm_closed_loop_"))
    work.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("ROS_LOG_DIR", str(work / "ros_log"))
    t0 = time.monotonic()
    plan = runs(args, work)
    results: list[dict | None] = [None] * len(plan)
    load = BusyLoad(max(0, args.load))
    # spawn, not fork: a fresh interpreter per worker, no rclpy or DDS state inherited
    with load, concurrent.futures.ProcessPoolExecutor(
            max_workers=max(1, args.jobs), mp_context=multiprocessing.get_context("spawn"),
            initializer=_worker_init) as pool:
        base = int(os.environ["ROS_DOMAIN_ID"])
        record = Path(args.record).resolve() if args.record else None
        futures = {pool.submit(drive, spec, work, _log, args.retries, not args.real_time,
                               _domain(base, i), record, args.pedal_feedback): i
                   for i, spec in enumerate(plan)}
        try:
            for fut in concurrent.futures.as_completed(futures):
                r = results[futures[fut]] = fut.result()
                _log(f"[{r['name']}] {r.get('outcome', r.get('reason', ''))}: jerk "
                     f"{_f(r.get('jerk_compliance_pct'), '.1f')} %, lateral max "
                     f"{_f(r.get('lateral_error_max_m'), '.3f')} m, "
                     f"{time.monotonic() - t0:.0f} s so far")
        except Unavailable as exc:
            for f in futures:
                f.cancel()
            print(f"closed loop: network namespaces unavailable: {exc}", file=sys.stderr)
            return 2
        load_figures = load.figures() if args.load > 0 else None
    missed = False
    if args.real_time:
        for r in results:
            if r.get("supported") is not False:
                r["goal_misses"] = goal_misses(r)
                missed = missed or bool(r["goal_misses"])
    out = [run_record(r, EXTRA) for r in results]
    judged = args.real_roads or args.mismatch
    if args.json:
        doc = {"runs": out, "wall_s": round(time.monotonic() - t0, 1), "work_dir": str(work),
               "pedal_feedback": (args.pedal_feedback if args.pedal_feedback is not None
                                  else defaults("controller")["use_pedal_feedback"])}
        if load_figures is not None:
            doc["load"] = load_figures
        print(json.dumps(clean(doc), indent=1, default=str))
    else:
        print(table(results, timing=args.real_time))
        if judged:
            print(targets_table(results))
        for r in results:
            if r.get("goal_misses"):
                print(f"{r['name']}: misses {'; '.join(r['goal_misses'])}")
        if load_figures is not None:
            print(f"load: {load_figures['busy_loops']} busy loop(s), CPU share of a core "
                  f"{load_figures['busy_core_share']}")
        print(f"{time.monotonic() - t0:.0f} s; logs and samples in {work}")
    if judged and any(r.get("targets_missed") for r in results
                      if r.get("supported") is not False):
        return 1
    return 1 if missed else 0


if __name__ == "__main__":
    raise SystemExit(main())
