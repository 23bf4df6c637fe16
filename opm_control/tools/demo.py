"""`make demo`: runs what the stack has today, as separate processes, and says what it did.

Today: the `preference` node starts; the passenger sets presets and a custom OPM through the
parameter service (the same call `python -m opm_control.pref` makes); a bad request is refused
with its reason; the node restarts and keeps the last preference. Then the `planner` plans the
1.3 km urban block under the cautious OPM and replans when the passenger switches to aggressive.
Controller, CAN bridge and mock vehicle join this demo as they land (see README, Status).
"""
from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path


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


def _planner_stage(env: dict[str, str]) -> int:
    """Plan the urban block under two OPMs; print what each plan is. Returns failures."""
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE",
                                           "ROS_LOG_DIR", "AMENT_PREFIX_PATH")})
    import rclpy
    from trajectory_msgs.msg import MultiDOFJointTrajectory

    from ..ros.convert import trajectory_arrays
    from ..ros.qos import LATCHED
    from ..topics import TRAJECTORY

    failures = 0
    rclpy.init()
    node = rclpy.create_node("opm_demo")
    got: list = []
    node.create_subscription(MultiDOFJointTrajectory, TRAJECTORY, got.append, LATCHED)

    def wait(count: int, timeout: float = 60.0) -> bool:
        deadline = time.monotonic() + timeout
        while len(got) < count and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
        return len(got) >= count

    def summary(label: str) -> None:
        a = trajectory_arrays(got[-1])
        print(f"  {label}: {len(a['t'])} points, travel time {a['t'][-1]:.1f} s, "
              f"top speed {a['v'].max() * 3.6:.1f} km/h, a_x [{a['a_x'].min():.2f}, "
              f"{a['a_x'].max():.2f}] m/s^2, max |a_y| {abs(a['a_y']).max():.2f} m/s^2")

    print("\n-- planner: the 1.3 km urban block (config/routes/urban_block.csv) --")
    failures += _pref(env, "cautious") != 0
    planner = _start(env, "planner")
    try:
        if wait(1):
            summary("cautious plan")
        else:
            print("  no trajectory within 60 s")
            failures += 1
        failures += _pref(env, "aggressive") != 0
        if wait(2):
            summary("replan, aggressive, from where the car would be now")
        else:
            print("  no replan within 60 s")
            failures += 1
    finally:
        node.destroy_node()
        rclpy.shutdown()
        log = _stop(planner)
    print("  planner log:\n    " + "\n    ".join(log.strip().splitlines()[-4:]))
    return failures


def _stop(proc: subprocess.Popen) -> str:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
    return proc.stdout.read() if proc.stdout else ""


def _pref(env: dict[str, str], *args: str) -> int:
    print(f"\n$ python -m opm_control.pref {' '.join(args)}", flush=True)
    return subprocess.run([sys.executable, "-m", "opm_control.pref", *args], env=env).returncode


def main() -> int:
    env = _env()
    state = Path(env["OPM_DEMO_DIR"]) / "preference.yaml"
    print("opm_control demo: the passenger preference service and the velocity planner.")
    print("Controller, CAN bridge and mock vehicle are not wired in yet; they join this demo "
          "when they land.\n")
    print(f"ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}, discovery on localhost only; "
          f"state file {state}")
    node = _start_preference(env, state)
    failures = 0
    try:
        failures += _pref(env, "show") != 0
        failures += _pref(env, "cautious") != 0
        failures += _pref(env, "custom", "1.0", "-1.2", "1.5", "0.8", "0.8") != 0
        print("\n(a deceleration limit must be negative: the node refuses and keeps the active one)")
        failures += _pref(env, "custom", "1.0", "0.9", "1.5", "0.8", "0.8") != 1
        failures += _pref(env, "aggressive") != 0
        print("\n-- restarting the preference node: the last accepted preference survives --")
        _stop(node)
        node = _start_preference(env, state)
        failures += _pref(env, "show") != 0
        failures += _planner_stage(env)
    finally:
        log = _stop(node)
    print("\npreference node log (last run):")
    print("  " + "\n  ".join(log.strip().splitlines()[-6:]))
    print("\nPresets (config/opm_presets.yaml):")
    subprocess.run([sys.executable, "-m", "opm_control.pref", "list"], env=env)
    if failures:
        print(f"\ndemo FAILED: {failures} step(s) did not behave as expected", file=sys.stderr)
        return 1
    print("\ndemo finished: every step behaved as expected.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
