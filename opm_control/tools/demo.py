"""`make demo`: runs what the stack has today, as separate processes, and says what it did.

Today (foundation): the `preference` node starts; the passenger sets presets and a custom OPM
through the parameter service (the same call `python -m opm_control.pref` makes); a bad request
is refused with its reason; the node restarts and keeps the last preference. Planner,
controller, CAN bridge and mock vehicle join this demo as they land (see README, Status).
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


def _start_preference(env: dict[str, str], state: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "opm_control.nodes.preference", "--ros-args",
         "-p", f"state_file:={state}"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        start_new_session=True)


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
    print("opm_control demo (foundation stage): the passenger preference service.")
    print("Planner, controller, CAN bridge and mock vehicle are not built yet; they join this "
          "demo when they land.\n")
    print(f"ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}, discovery on localhost only; "
          f"state file {state}")
    node = _start_preference(env, state)
    failures = 0
    try:
        time.sleep(1.0)
        failures += _pref(env, "show") != 0
        failures += _pref(env, "cautious") != 0
        failures += _pref(env, "custom", "1.0", "-1.2", "1.5", "0.8", "0.8") != 0
        print("\n(a deceleration limit must be negative: the node refuses and keeps the active one)")
        failures += _pref(env, "custom", "1.0", "0.9", "1.5", "0.8", "0.8") != 1
        failures += _pref(env, "aggressive") != 0
        print("\n-- restarting the preference node: the last accepted preference survives --")
        _stop(node)
        node = _start_preference(env, state)
        time.sleep(1.0)
        failures += _pref(env, "show") != 0
    finally:
        log = _stop(node)
    print("\npreference node log (last run):")
    print("  " + "\n  ".join(log.strip().splitlines()))
    print("\nPresets (config/opm_presets.yaml):")
    subprocess.run([sys.executable, "-m", "opm_control.pref", "list"], env=env)
    if failures:
        print(f"\ndemo FAILED: {failures} step(s) did not behave as expected", file=sys.stderr)
        return 1
    print("\ndemo finished: every step behaved as expected.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
