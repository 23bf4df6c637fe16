"""`make demo`: the stack end to end, every node a separate process, and what it did.

1. The `preference` node starts; the passenger sets presets and a custom OPM through the
   parameter service (the same call `python -m opm_control.pref` makes); a bad request is
   refused with its reason; the node restarts and keeps the last preference.
2. The whole stack (preference, planner, controller, can_bridge, mock_vehicle) drives the
   1.3 km urban block on the mock's simulated time: cautious at the start, the passenger
   asks for aggressive on the way. The figures are printed beside the paper's; out/demo/
   (OPM_DEMO_OUT, or --out) gets report.json (the schema of bench/closed_loop.py --json, with
   the bus and network the drive used) and the figures of tools/plots.py (matplotlib, PNG and
   SVG): gg (the G-G diagram) and drive (speed, lateral error and jerks along the route);
   out/demo/drive/drive.mcap is the drive's recording (every topic and the CAN frames,
   tools/recording.py), from which the drive's figures are recomputed as a check.

Every step is checked, and the demo exits 1 naming each step that fell short (a line
`FAIL <step>: <what was measured>`): each request's answer, the refused request leaving the
active OPM as it was and the restart restoring exactly the last one (both read back from the
node); the drive at rest at the end, per OPM segment (cautious, the transition under the more
lenient of both, aggressive) the share of samples inside the OPM in force there that
closed_loop.GOALS asks (acceleration and jerk), the lateral error within GOALS, a new plan
within the planner's replan_lookahead_s of the preference change, the lane change ending within
LANE_CENTRE_TOLERANCE_M of the new lane's centre.

The drive's network (opm_control/tools/network.py): as root a network namespace of its own
(CI); as an ordinary user socketcan on vcan0 if the host has it up, else udp_loopback, a
bus that needs no privileges and sends nothing off the machine (docs/can.md). DDS stays on
localhost in a domain of the run's own in every case.

    python -m opm_control.tools.demo [--out DIR] [--drive-only] [--route CSV]
        [--start-opm PRESET] [--change-to PRESET] [--change-at S] [--lane-change-at M]
"""
from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DRIVE_ROUTE = "urban_block.csv"            # (--route)
DRIVE_OPMS = ("cautious", "aggressive")    # the preset at the start, the passenger's change
CHANGE_AT_S = 30.0                         # s of simulated time after the plan (--change-at)
LANE_CHANGE = (550.0, "left")              # m along the route where the passenger asks
DRIVE_TIMEOUT_S = 900.0                    # s of wall-clock time for the drive
#: What the drive must show (issue 13): per OPM segment (the first OPM, the transition under
#: the more lenient of both, the new OPM) the accel and jerk compliance of closed_loop.GOALS
#: against the OPM in force there, its lateral error at most GOALS' ... and the lane change
#: ending this close (m) to the new lane's centre line.
LANE_CENTRE_TOLERANCE_M = 0.10


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 100)))
    run = Path(tempfile.mkdtemp(prefix="opm_demo_"))
    env.setdefault("ROS_LOG_DIR", str(run / "ros_log"))
    env["OPM_DEMO_DIR"] = str(run)
    prefixes = [p for p in env.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    if sys.prefix not in prefixes:
        env["AMENT_PREFIX_PATH"] = os.pathsep.join([sys.prefix, *prefixes])
    return env


def _start(env: dict[str, str], node: str, *params: str) -> subprocess.Popen:
    args = [sys.executable, "-m", f"opm_control.nodes.{node}", "--ros-args"]
    for p in params:
        args += ["-p", p]
    return subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)


def _start_preference(env: dict[str, str], state: Path) -> subprocess.Popen:
    return _start(env, "preference", f"state_file:={state}")


def _drive_stage(env: dict[str, str], out: Path, route: str = DRIVE_ROUTE,
                 opms: tuple[str, str] = DRIVE_OPMS, change_at_s: float = CHANGE_AT_S,
                 lane_change: tuple[float, str] | None = LANE_CHANGE) -> int:
    """The whole stack drives the route on simulated time; the passenger switches from
    opms[0] to opms[1] change_at_s into the drive and asks for a lane change at
    lane_change[0] m (None: none). Prints the figures beside the paper's, writes
    report.json and the figures (gg, drive: PNG and SVG) to out. Returns failures."""
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE",
                                           "ROS_LOG_DIR", "AMENT_PREFIX_PATH")})
    import numpy as np

    from ..opm import load_presets
    from .closed_loop import DriveError, Unavailable, run_drive
    from .plots import write_drive_figures
    from .report import PAPER_INSIDE_PCT, PAPER_LATERAL_M, run_record

    first, then = opms
    print(f"\n-- the drive: {route} under {first}; {change_at_s:.0f} s in, the passenger "
          f"asks for {then}"
          + (f"; at {lane_change[0]:.0f} m for a lane change to the {lane_change[1]}"
             if lane_change else "") + " --", flush=True)
    print("   preference, planner, lane_change, controller, can_bridge and mock_vehicle, each a "
          "process, on the mock's simulated time (lockstep)")
    try:
        res = run_drive(route, first, preference_change=(change_at_s, then),
                        lane_change_at_s=lane_change, timeout_s=DRIVE_TIMEOUT_S,
                        work_dir=out / "drive", mcap=True,
                        name=f"urban-{first}-then-{then}", log=lambda m: print("  " + m))
    except Unavailable as exc:
        print(f"  no network for the drive: {exc}")
        return 1
    except DriveError as exc:
        print(f"  the stack did not come up: {exc}")
        return 1
    net = res.get("network", {})
    print(f"\n  CAN bus: {res.get('bus')} ({net.get('kind')}: {net.get('why')}); DDS on "
          f"localhost, ROS_DOMAIN_ID {env['ROS_DOMAIN_ID']}")
    f = (lambda v, k=1.0, fmt=".1f": "-" if v is None or v != v else format(k * v, fmt))
    lc = res.get("lane_change", {})
    if lc.get("accepted") and lc.get("new_plan"):
        print(f"\n  lane change: {lc['message']}")
        print(f"  during it: |a_y| max {f(lc.get('max_abs_a_y'), fmt='.2f')} m/s^2, |j_y| max "
              f"{f(lc.get('max_abs_j_y'), fmt='.2f')} m/s^3, lateral error max "
              f"{f(lc.get('lateral_error_max_m'), 100)} cm; the car ended "
              f"{f(lc.get('final_offset_m'), fmt='.2f')} m left of the route (one lane: 3.5 m)")
    print(f"\n  planned {f(res.get('planned_time_s'))} s ({first} plan), driven "
          f"{f(res.get('travel_time_s'))} s; stopped {f(res.get('end_error_m'), fmt='.2f')} m "
          f"before the end")
    print(f"  {'segment':44} {'samples':>7} {'accel %':>8} {'jerk %':>7} {'jerk est %':>10}")
    labels = (f"{first}, until the request", f"the more lenient of both, in transition",
              f"{then}, after the new plan took over")
    for label, seg in zip(labels, res.get("opm_segments", [])):
        print(f"  {label:44} {seg['samples']:>7} {f(seg['accel_compliance_pct']):>8} "
              f"{f(seg['jerk_compliance_pct']):>7} {f(seg['jerk_compliance_estimated_pct']):>10}")
    print(f"  {'whole drive':44} {res.get('samples', 0):>7} "
          f"{f(res.get('accel_compliance_pct')):>8} {f(res.get('jerk_compliance_pct')):>7} "
          f"{f(res.get('jerk_compliance_estimated_pct')):>10}")
    print(f"  lateral error from the path: max {f(res.get('lateral_error_max_m'), 100)} cm, "
          f"RMS {f(res.get('lateral_error_rms_m'), 100)} cm")
    print(f"  the paper (Bae et al. 2019): {PAPER_INSIDE_PCT['cautious']} % (cautious) and "
          f"{PAPER_INSIDE_PCT['aggressive']} % (aggressive) of the samples inside the OPM's "
          f"acceleration box, lateral error under {100 * PAPER_LATERAL_M:.0f} cm; jerk not "
          f"measured")
    record = run_record(res, ("outcome", "reached_end", "bus", "network", "time_base",
                              "preset", "preference_change", "lane_change", "opm_segments",
                              "end_error_m", "samples",
                              "max_abs_j_x", "max_abs_j_y", "wall_s"))
    (out / "report.json").write_text(json.dumps({"runs": [record]}, indent=1) + "\n")
    samples = out / "drive" / "samples.npz"
    if samples.is_file():
        series = dict(np.load(samples))
        presets = load_presets()
        opm_a, opm_b = presets[first].opm, presets[then].opm
        figures = write_drive_figures(out, series, [opm_a, opm_a.lenient(opm_b), opm_b],
                                      labels, title=Path(route).name)
        print(f"\n  written: {out / 'report.json'}, "
              + ", ".join(str(p.name) for p in figures) + f" (in {out}); logs and samples in "
              f"{out / 'drive'}")
    return _report_checks("the drive", drive_checks(res, labels, lane_change is not None)
                          + recording_checks(res))


def recording_checks(res: dict) -> list[tuple[str, bool, str]]:
    """The drive's MCAP (tools/recording.py): written whole, and the drive's figures
    recomputed from it alone are the drive's."""
    from . import recording
    info = res.get("mcap") or {}
    path = Path(info.get("file", ""))
    if not path.is_file():
        return [("the drive's MCAP recording", False, f"no file ({info})")]
    print(f"\n  recording: {path} ({path.stat().st_size / 1e6:.1f} MB, {info['messages']} "
          f"messages on {len(info['topics'])} topics; `python -m opm_control.tools.recording "
          f"info|metrics FILE`, Foxglove, ros2 bag info)", flush=True)
    checks = [("every node's MCAP written whole", not info["truncated"],
               f"cut short: {info['truncated'] or 'none'}")]
    try:
        diffs = recording.compare(res, recording.drive_metrics(path))
    except (OSError, ValueError) as exc:
        diffs = [f"cannot read it: {exc}"]
    checks.append(("the drive's figures recomputed from the recording alone are the drive's",
                   not diffs, "; ".join(diffs) or f"{len(recording.COMPARED)} figures and "
                   "the OPM segments agree"))
    return checks


def drive_checks(res: dict, labels: tuple[str, ...],
                 lane_change: bool = True) -> list[tuple[str, bool, str]]:
    """(step, passed, what was measured) of every goal of the drive (module constants); the
    lane change's only when one was asked for."""
    from ..ros.params import defaults
    from .closed_loop import GOALS
    checks = [("the car came to rest at the end of the route",
               res.get("outcome") == "rest_at_end" and bool(res.get("reached_end")),
               f"outcome {res.get('outcome')}, {res.get('end_error_m')} m before the end")]
    segments = res.get("opm_segments") or []
    checks.append(("three OPM segments (first, transition, new)", len(segments) == len(labels),
                   f"{len(segments)} segments"))
    for label, seg in zip(labels, segments):
        for key, what in (("accel_compliance_pct", "acceleration"),
                          ("jerk_compliance_pct", "jerk")):
            v, goal = seg.get(key), GOALS[key]
            checks.append((f"{label}: {what} inside the OPM in force >= {goal:g} %",
                           v is not None and v >= goal,
                           f"{v} % of {seg.get('samples')} samples"))
    lat = res.get("lateral_error_max_m")
    max_lat = GOALS["lateral_error_max_m"]
    checks.append((f"lateral error at most {100 * max_lat:g} cm",
                   lat is not None and lat <= max_lat, f"{lat} m"))
    pc = res.get("preference_change") or {}
    bound = float(defaults("planner")["replan_lookahead_s"])
    after = pc.get("new_plan_after_s")
    checks.append((f"a new plan within {bound:g} s of the preference change (the planner's "
                   f"replan_lookahead_s)", bool(pc.get("new_plan")) and after is not None
                   and after <= bound, f"new plan {pc.get('new_plan')}, after {after} s"))
    if not lane_change:
        return checks
    lc = res.get("lane_change") or {}
    lane = defaults("lane_change")
    want = ((lc.get("lane_to", lane["route_lane"]) - lane["route_lane"])
            * float(lane["lane_width"]))
    end = lc.get("final_offset_m")
    checks.append(("the lane change was accepted and planned",
                   bool(lc.get("accepted") and lc.get("new_plan")),
                   str(lc.get("message", "no answer"))))
    checks.append((f"the lane change ended within {100 * LANE_CENTRE_TOLERANCE_M:g} cm of the "
                   f"new lane's centre ({want:g} m left of the route)",
                   bool(lc.get("accepted")) and want != 0.0 and end is not None
                   and abs(end - want) <= LANE_CENTRE_TOLERANCE_M, f"{end} m left"))
    return checks


def _report_checks(stage: str, checks: list[tuple[str, bool, str]]) -> int:
    print(f"\n  checks of {stage}:")
    for step, ok, measured in checks:
        print(f"  {'ok  ' if ok else 'FAIL'} {step}: {measured}")
    return sum(1 for _, ok, _ in checks if not ok)


def _stop(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
    return proc.stdout.read() if proc.stdout else ""


def _pref(env: dict[str, str], *args: str) -> tuple[int, str]:
    """Run the preference CLI as the passenger would; print and return its exit code and
    output."""
    print(f"\n$ python -m opm_control.pref {' '.join(args)}", flush=True)
    done = subprocess.run([sys.executable, "-m", "opm_control.pref", *args], env=env,
                          capture_output=True, text=True)
    text = (done.stdout + done.stderr).strip()
    if text:
        print(text, flush=True)
    return done.returncode, text


def _active(text: str) -> str | None:
    """The active preference a `pref` answer names ("<preset> a_x_max=... j_y_max=..."),
    whatever verb precedes it."""
    for line in text.splitlines():
        if "active: " in line:
            return line.split("active: ", 1)[1].strip()
    return None


def _preference_stage(env: dict[str, str], state: Path) -> int:
    """The passenger's requests through the parameter service, each read back. Returns
    failures."""
    from ..opm import load_presets
    from ..pref import EXIT_REFUSED
    checks: list[tuple[str, bool, str]] = []
    node = _start_preference(env, state)
    try:
        rc, text = _pref(env, "show")
        checks.append(("the preference node answers", rc == 0, f"exit {rc}"))
        rc, text = _pref(env, "cautious")
        checks.append(("cautious accepted", rc == 0 and (_active(text) or "").startswith(
            "cautious "), f"exit {rc}, active {_active(text)}"))
        rc, text = _pref(env, "custom", "1.0", "-1.2", "1.5", "0.8", "0.8")
        custom = _active(text)
        checks.append(("a valid custom OPM accepted", rc == 0 and custom is not None
                       and custom.startswith("custom "), f"exit {rc}, active {custom}"))
        print("\n(a deceleration limit must be negative: the node refuses and keeps the active "
              "one)")
        rc, text = _pref(env, "custom", "1.0", "0.9", "1.5", "0.8", "0.8")
        checks.append(("an invalid custom OPM refused with its reason",
                       rc == EXIT_REFUSED and "refused: " in text, f"exit {rc}"))
        rc, text = _pref(env, "show")
        checks.append(("the refused request left the active OPM as it was (read back)",
                       rc == 0 and _active(text) == custom,
                       f"before {custom}; after {_active(text)}"))
        rc, text = _pref(env, "aggressive")
        last = _active(text)
        checks.append(("aggressive accepted", rc == 0 and (last or "").startswith(
            "aggressive "), f"exit {rc}, active {last}"))
        print("\n-- restarting the preference node: the last accepted preference survives --")
        _stop(node)
        node = _start_preference(env, state)
        rc, text = _pref(env, "show")
        want = load_presets()["aggressive"].opm
        got = _active(text)
        checks.append(("the restart restored exactly the last OPM (read back)",
                       rc == 0 and got == last and got is not None
                       and _values(got) == want.as_tuple(),
                       f"before the restart {last}; after {got}"))
    finally:
        log = _stop(node)
    print("\npreference node log (last run):")
    print("  " + "\n  ".join(log.strip().splitlines()[-6:]))
    return _report_checks("the preference service", checks)


def _values(active: str) -> tuple[float, ...]:
    """The five values of a `pref` answer's active preference, in FIELDS order."""
    from ..opm import FIELDS
    kv = dict(tok.split("=", 1) for tok in active.split() if "=" in tok)
    return tuple(float(kv[f]) for f in FIELDS)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m opm_control.tools.demo",
                                 description="the preference service, then the whole stack "
                                             "driving a route (the urban block by default)")
    ap.add_argument("--out", default=os.environ.get("OPM_DEMO_OUT", "out/demo"),
                    help="folder for report.json, the figures and the drive's logs "
                         "(default: $OPM_DEMO_OUT or out/demo)")
    ap.add_argument("--drive-only", action="store_true",
                    help="only the drive (skip the preference service's steps)")
    ap.add_argument("--route", default=DRIVE_ROUTE,
                    help="route CSV of the drive; relative names under config/routes/ "
                         "(default %(default)s; e.g. real/helsinki_punavuori.csv)")
    ap.add_argument("--start-opm", default=DRIVE_OPMS[0], help="preset at the start "
                    "(default %(default)s)")
    ap.add_argument("--change-to", default=DRIVE_OPMS[1], help="preset the passenger asks for "
                    "on the way (default %(default)s)")
    ap.add_argument("--change-at", type=float, default=CHANGE_AT_S, metavar="S",
                    help="s of simulated time after the plan (default %(default)g)")
    ap.add_argument("--lane-change-at", type=float, default=LANE_CHANGE[0], metavar="M",
                    help="m along the route where the passenger asks for a lane change to "
                         "the left (default %(default)g; 0: none)")
    args = ap.parse_args(argv)
    from ..opm import load_presets
    presets = load_presets()
    for opt in ("start_opm", "change_to"):
        if getattr(args, opt) not in presets:
            ap.error(f"--{opt.replace('_', '-')}: unknown preset {getattr(args, opt)!r} "
                     f"(one of {', '.join(sorted(presets))})")
    if args.change_at < 0.0 or args.lane_change_at < 0.0:
        ap.error("--change-at and --lane-change-at must be >= 0")
    drive = dict(route=args.route, opms=(args.start_opm, args.change_to),
                 change_at_s=args.change_at,
                 lane_change=(args.lane_change_at, LANE_CHANGE[1]) if args.lane_change_at > 0
                 else None)
    out = Path(args.out).resolve()
    env = _env()
    if args.drive_only:
        out.mkdir(parents=True, exist_ok=True)
        failures = _drive_stage(env, out, **drive)
        return _verdict(failures)
    state = Path(env["OPM_DEMO_DIR"]) / "preference.yaml"
    print("opm_control demo: the passenger's preference service, then the whole stack "
          "driving " + args.route + ".\n")
    print(f"ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}, discovery on localhost only; "
          f"state file {state}")
    failures = _preference_stage(env, state)
    print("\nPresets (config/opm_presets.yaml):")
    subprocess.run([sys.executable, "-m", "opm_control.pref", "list"], env=env)
    out.mkdir(parents=True, exist_ok=True)
    failures += _drive_stage(env, out, **drive)
    return _verdict(failures)


def _verdict(failures: int) -> int:
    if failures:
        print(f"\ndemo FAILED: {failures} step(s) did not behave as expected", file=sys.stderr)
        return 1
    print("\ndemo finished: every step behaved as expected.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
