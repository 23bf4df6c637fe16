"""Benchmark of the planner node's answer time: from a request (a new OPM on /opm/active, a new
reference path from the lane_change node) to the trajectory's publication, and where the time
goes. Prints one JSON document.

    .venv/bin/python bench/planner_latency.py                 # the machine as it is
    .venv/bin/python bench/planner_latency.py --load 3        # with 3 busy loops beside it
    .venv/bin/python bench/planner_latency.py --src /tmp/old  # another opm_control tree

It runs the `planner` (route_file '', so it plans on /planning/reference_path) and the
`lane_change` node as separate processes, as the stack does (urban block, the route's lane of
two); this process plays the passenger and the car:

- the OPM (cautious at first) is published here on /opm/active, as the preference node does;
- the car follows the newest trajectory exactly, by its clock and stamp (position, yaw,
  speed from the trajectory at now - stamp), and publishes /localization/odometry at 20 Hz;
- requests, one after the answer to the last, --gap s apart: a change of OPM (aggressive and
  cautious in turn) and a lane change (~/change_left and ~/change_right in turn, asked for
  while the car cruises; when refused, e.g. in a turn, the next is an OPM change). The first
  comes --first s after the first plan: when the NLPs were still built after the first plan,
  that was the slow case.

Per request: what (`opm` or `lane`), when (s after the first plan), `e2e_s` (this process: the
OPM's publication or the lane-change call to the trajectory's arrival here), and the planner's
own breakdown from /diagnostics (node clock, system time on one machine): `delivery_s` (the
message's publication to the planner's callback: DDS, the executor, the GIL; for the OPM
measured against this process's publication), `route_s` (reading and smoothing a path),
`wait_s` (queued to the worker's start; `wait_prebuild_s` of it behind an NLP being
prebuilt), `build_s` (NLPs built during the plan), `solve_s` (the rest of plan()),
`stitch_s`, `publish_s` (message and publication), `total_s` (callback to publication) and
`cpu_s` (the worker thread's CPU time of that plan). For lane changes also the lane_change
node's `plan_latency_s` and `late_plans` (its count of answers that came with the car already
in the manoeuvre). Also: `first_plan_s_after_start`, `prebuilt`, `prebuild_s`,
`prebuild_cpu_s` (the planner's NLP builds), failed plans, and `summary` (median and max of
each part: all, opm, lane). The machine's load (`uptime`) before and after is part of the
output: every time here depends on it (2 shared cores). `targets` and `targets_missed`
(judge()): it exits 1 when one is missed.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

COMPONENTS = ("delivery_s", "route_s", "wait_s", "wait_prebuild_s", "start_s", "build_s",
              "solve_s", "stitch_s", "publish_s", "total_s", "cpu_s")


def uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True,
                              timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def loadavg() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def set_environment(run_dir: str) -> None:
    """DDS on this machine, in a domain of its own; logs in run_dir; the venv as the ament
    prefix (the nodes find the installed share/config there)."""
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    # above the tests' 1-100 (make test, pytest), so that a run beside them shares no domain
    # (valid on Linux up to 232; a port of the ephemeral range may be taken, then DDS moves on)
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(101, 200)))
    os.environ["ROS_LOG_DIR"] = os.path.join(run_dir, "ros_log")
    os.environ["ROS_HOME"] = os.path.join(run_dir, "ros_home")
    os.environ["PYTHONDONTWRITEBYTECODE"] = "1"
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    if sys.prefix not in prefixes:
        os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join([sys.prefix, *prefixes])


class Node:
    """A node process (python -m opm_control.nodes.<module>) with its log in a file."""

    def __init__(self, module: str, params: dict, src: Path, run_dir: str):
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(src), *[p for p in env.get(
            "PYTHONPATH", "").split(os.pathsep) if p]])
        args = [sys.executable, "-m", f"opm_control.nodes.{module}", "--ros-args"]
        for k, v in params.items():
            args += ["-p", f"{k}:={v}"]
        self.log_path = os.path.join(run_dir, f"{module}.log")
        self.log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(args, stdout=self.log, stderr=subprocess.STDOUT,
                                     cwd=run_dir, env=env, start_new_session=True)

    def stop(self) -> None:
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGINT)
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
            except ProcessLookupError:
                pass
        self.log.close()


def judge(result: dict) -> tuple[dict, list[str]]:
    """The targets of an answer (printed beside the figures) and the ones missed: every
    request answered (a lane change the lane_change node refuses with its reason, e.g. in a
    turn, is answered: it asks the planner for nothing); at least one lane change planned;
    each answer within the planner's replan_lookahead_s (params.yaml), or a stitched replan
    arrives after the car has passed its start; no failed plan; no lane change planned with
    the car already in the manoeuvre."""
    from opm_control.ros.params import defaults
    lookahead = float(defaults("planner")["replan_lookahead_s"])
    targets = {"unanswered": 0, "lane_changes_planned_min": 1, "e2e_max_s": lookahead,
               "failures": 0, "late_lane_plans": 0}
    rows = result["requests"]
    worst = result["summary"]["all"].get("e2e_s", {}).get("max", float("inf"))
    missed = []
    unanswered = sum(1 for r in rows if "e2e_s" not in r and not r.get("refused"))
    if not rows or unanswered:
        missed.append(f"unanswered {unanswered} of {len(rows)} requests")
    lanes = sum(1 for r in rows if r.get("kind") == "lane" and "e2e_s" in r)
    if lanes < 1:
        missed.append("lane_changes_planned 0 < 1: every lane change was refused or lost")
    if not worst <= lookahead:
        missed.append(f"e2e_max_s {worst} > {lookahead} (replan_lookahead_s)")
    if result.get("failures") is None:
        missed.append("failures unknown: the planner's /diagnostics never arrived")
    elif str(result["failures"]) != "0":
        missed.append(f"failures {result['failures']} > 0")
    if result["summary"]["late_lane_plans"]:
        missed.append(f"late_lane_plans {result['summary']['late_lane_plans']} > 0")
    return targets, missed


def summarise(rows: list[dict]) -> dict:
    out = {}
    for key in COMPONENTS + ("e2e_s",):
        vals = [r[key] for r in rows if isinstance(r.get(key), (int, float))
                and r[key] == r[key]]
        if vals:
            out[key] = {"median": round(statistics.median(vals), 3),
                        "max": round(max(vals), 3)}
    out["n"] = len(rows)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--load", type=int, default=0,
                    help="busy-loop processes to start beside the nodes (killed at the end)")
    ap.add_argument("--requests", type=int, default=12)
    ap.add_argument("--gap", type=float, default=2.0,
                    help="s from an answer to the next request")
    ap.add_argument("--first", type=float, default=0.5,
                    help="s from the first plan to the first request")
    ap.add_argument("--src", type=Path, default=ROOT,
                    help="directory holding the opm_control package the nodes run")
    ap.add_argument("--planner-param", action="append", default=[],
                    help="extra planner parameter k:=v (repeatable)")
    ap.add_argument("--timeout", type=float, default=40.0,
                    help="s to wait for one answer")
    ap.add_argument("--keep-logs", action="store_true")
    args = ap.parse_args()

    run_dir = tempfile.mkdtemp(prefix="planner_latency_")
    set_environment(run_dir)
    sys.path.insert(0, str(ROOT))
    import numpy as np
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.time import Time
    from std_msgs.msg import Float64MultiArray
    from std_srvs.srv import Trigger
    from trajectory_msgs.msg import MultiDOFJointTrajectory

    from opm_control import topics
    from opm_control.opm import preset
    from opm_control.ros.convert import opm_to_msg, trajectory_arrays, yaw_to_quaternion
    from opm_control.ros.qos import LATCHED, STREAM

    result: dict = {"bench": "planner_latency", "uptime_before": uptime(),
                    "loadavg_before": loadavg(), "cpus": os.cpu_count(),
                    "busy_loops": args.load, "src": str(args.src),
                    "planner_params": args.planner_param, "requests": []}
    loads: list[subprocess.Popen] = []
    nodes: list[Node] = []
    rclpy.init()
    node = rclpy.create_node(f"planner_latency_bench_{os.getpid()}")
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    lock = threading.Lock()
    state = {"traj": [], "diag": {}, "lane_diag": {}, "car": None}
    running = True

    def clock_ns() -> int:
        return node.get_clock().now().nanoseconds

    def on_traj(msg):
        now = clock_ns()
        arr = trajectory_arrays(msg)
        with lock:
            state["traj"].append((now, Time.from_msg(msg.header.stamp).nanoseconds, arr))

    def on_diag(msg):
        for st in msg.status:
            kv = {v.key: v.value for v in st.values}
            with lock:
                if st.name.startswith("planner"):
                    state["diag"] = kv
                    if "latency_plan" in kv:
                        state.setdefault("plans", {})[int(kv["latency_plan"])] = kv
                elif st.name.startswith("lane_change"):
                    state["lane_diag"] = kv

    node.create_subscription(MultiDOFJointTrajectory, topics.TRAJECTORY, on_traj, LATCHED)
    node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, on_diag, 50)
    pub_opm = node.create_publisher(Float64MultiArray, topics.OPM_ACTIVE, LATCHED)
    pub_odom = node.create_publisher(Odometry, topics.ODOMETRY, STREAM)
    cli = {d: node.create_client(Trigger, f"/{topics.LANE_CHANGE_NODE}/change_{d}")
           for d in ("left", "right")}

    def spin():
        while running:
            executor.spin_once(timeout_sec=0.02)

    def car():
        """The car exactly on the newest trajectory, by its clock: odometry at 20 Hz."""
        while running:
            with lock:
                last = state["traj"][-1] if state["traj"] else None
            if last is not None:
                _, stamp, arr = last
                now = clock_ns()
                t = min(max((now - stamp) * 1e-9, 0.0), float(arr["t"][-1]))
                x, y = np.interp(t, arr["t"], arr["x"]), np.interp(t, arr["t"], arr["y"])
                yaw = np.interp(t, arr["t"], np.unwrap(arr["yaw"]))
                v = float(np.interp(t, arr["t"], arr["v"]))
                msg = Odometry()
                msg.header.stamp = Time(nanoseconds=now).to_msg()
                msg.header.frame_id = "map"
                msg.child_frame_id = "base_link"
                msg.pose.pose.position.x, msg.pose.pose.position.y = float(x), float(y)
                msg.pose.pose.orientation = yaw_to_quaternion(float(yaw))
                msg.twist.twist.linear.x = v
                pub_odom.publish(msg)
                a = float(np.interp(t, arr["t"], arr["a_x"]))
                with lock:
                    state["car"] = (t, v, float(arr["t"][-1]), a)
            time.sleep(0.05)

    threads = [threading.Thread(target=spin, daemon=True),
               threading.Thread(target=car, daemon=True)]
    for th in threads:
        th.start()

    def wait_for(cond, timeout):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if cond():
                return True
            time.sleep(0.01)
        return False

    try:
        for _ in range(args.load):
            # each in a session of its own: with the kernel's autogroup scheduling (on here),
            # loops in one session would share one group's CPU share, like one process
            loads.append(subprocess.Popen([sys.executable, "-c", "while 1: pass"],
                                          start_new_session=True))
        params = {"route_file": "''"}
        for kv in args.planner_param:
            k, v = kv.split(":=", 1)
            params[k] = v
        t_start = clock_ns()
        nodes.append(Node("planner", params, args.src, run_dir))
        nodes.append(Node("lane_change", {}, args.src, run_dir))
        opm_names = ["aggressive", "cautious"]
        pub_opm.publish(opm_to_msg(preset("cautious")))
        if not wait_for(lambda: len(state["traj"]) >= 1, 120):
            raise RuntimeError("no first trajectory within 120 s")
        with lock:
            t_first = state["traj"][0][0]
        result["first_plan_s_after_start"] = round((t_first - t_start) * 1e-9, 3)
        wait_for(lambda: 1 in state.get("plans", {}), 5)
        with lock:
            result["first_plan"] = {k: state.get("plans", {}).get(1, {}).get("latency_" + k)
                                    for k in ("total_s", "build_s", "solve_s", "cpu_s")}
        time.sleep(args.first)
        kind = "opm"
        direction = "left"
        n_opm = 0
        for i in range(args.requests):
            if kind == "lane":
                # a lane change is asked for while the car cruises (the lane_change node
                # designs the manoeuvre at the speed of the moment)
                def cruising():
                    with lock:
                        c = state["car"]
                    return c is not None and c[1] > 6.0 and abs(c[3]) < 0.05
                if not wait_for(cruising, 8.0):
                    kind = "opm"
            with lock:
                n_traj = len(state["traj"])
                n_plans = max(state.get("plans", {1: None}))
                n_fail = int(state["diag"].get("failures", "0"))
                car_state = state["car"]
            if car_state is not None and car_state[2] - car_state[0] < 15.0:
                result["stopped_early"] = "the car is near the end of the route"
                break
            row = {"i": i, "kind": kind,
                   "t_after_first_plan_s": round((clock_ns() - t_first) * 1e-9, 3),
                   "loadavg": loadavg()[0]}
            t_req = clock_ns()
            if kind == "opm":
                name = opm_names[n_opm % 2]
                n_opm += 1
                row["opm"] = name
                pub_opm.publish(opm_to_msg(preset(name)))
            else:
                row["direction"] = direction
                if not cli[direction].wait_for_service(timeout_sec=10):
                    raise RuntimeError("lane_change services not available")
                fut = cli[direction].call_async(Trigger.Request())
                wait_for(fut.done, 20)
                res = fut.result()
                if res is None or not res.success:
                    if res is None:
                        row["no_answer"] = True        # the service call timed out
                    else:
                        row["refused"] = res.message or "refused without a reason"
                    result["requests"].append(row)
                    kind = "opm"
                    time.sleep(0.5)
                    continue
                direction = "right" if direction == "left" else "left"
            ok = wait_for(lambda: len(state["traj"]) > n_traj or int(
                state["diag"].get("failures", "0")) > n_fail, args.timeout)
            if not ok:
                row["timeout"] = True
                result["requests"].append(row)
                break
            if len(state["traj"]) == n_traj:
                with lock:
                    row["failed"] = state["diag"].get("last_error", "")
                    row["failed_after_s"] = round((clock_ns() - t_req) * 1e-9, 3)
                result["requests"].append(row)
                kind = "lane" if kind == "opm" else "opm"
                time.sleep(args.gap)
                continue
            with lock:
                t_arr = state["traj"][n_traj][0]
            row["e2e_s"] = round((t_arr - t_req) * 1e-9, 4)
            wait_for(lambda: n_plans + 1 in state.get("plans", {}), 5)
            with lock:
                kv = state.get("plans", {}).get(n_plans + 1, {})
                lane = dict(state["lane_diag"])
            for key in COMPONENTS:
                if "latency_" + key in kv:
                    row[key] = float(kv["latency_" + key])
            if kind == "opm" and "request_time" in kv:
                row["delivery_s"] = round(float(kv["request_time"]) - t_req * 1e-9, 4)
            if not kv:
                row["no_diagnostics"] = True
            row["request"] = kv.get("latency_request", "")
            row["last_start"] = kv.get("last_start", "")
            row["stitched"] = kv.get("stitched")
            row["seam_passed"] = kv.get("seam_passed")
            row["prebuilt_so_far"] = kv.get("prebuilt")
            if kind == "lane":
                wait_for(lambda: state["lane_diag"].get("plan_latency_s") not in
                         (None, lane.get("plan_latency_s"), "nan"), 3)
                with lock:
                    lane = dict(state["lane_diag"])
                row["plan_latency_s"] = float(lane.get("plan_latency_s", "nan"))
                row["late_plans"] = int(lane.get("late_plans", "0"))
            result["requests"].append(row)
            kind = "lane" if kind == "opm" else "opm"
            time.sleep(args.gap)
        with lock:
            diag = dict(state["diag"])
        result["prebuilt"] = diag.get("prebuilt")
        result["prebuild_s"] = diag.get("prebuild_s")
        result["prebuild_cpu_s"] = diag.get("prebuild_cpu_s")
        result["failures"] = diag.get("failures")
        result["last_error"] = diag.get("last_error")
    finally:
        running = False
        for p in loads:
            p.kill()
            p.wait()
        for n in reversed(nodes):
            n.stop()
        for th in threads:
            th.join(timeout=2)
        node.destroy_node()
        rclpy.shutdown()
    answered = [r for r in result["requests"] if "e2e_s" in r]
    result["summary"] = {
        "all": summarise(answered),
        "opm": summarise([r for r in answered if r["kind"] == "opm"]),
        "lane": summarise([r for r in answered if r["kind"] == "lane"]),
        "behind_a_prebuild": summarise([r for r in answered
                                        if r.get("wait_prebuild_s", 0) > 0]),
        "late_lane_plans": max([r.get("late_plans", 0) for r in answered], default=0),
    }
    result["uptime_after"] = uptime()
    result["loadavg_after"] = loadavg()
    result["targets"], result["targets_missed"] = judge(result)
    if args.keep_logs:
        result["logs"] = run_dir
    else:
        shutil.rmtree(run_dir, ignore_errors=True)
    print(json.dumps(result, indent=1))
    return 1 if result["targets_missed"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
