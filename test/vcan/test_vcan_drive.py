"""The whole stack against a real vcan0 (issue 5), run by `make test-vcan`: in the qemu VM of
.ci/vcan/ (or natively on a host that has vcan0 up).

preference, lane_change, planner, controller, can_bridge and mock_vehicle run as separate
processes (the launch file's arrangement: the planner takes its path from lane_change), on
mock_vehicle's simulated time in lockstep (the VM emulates the CPU, 15 to 70 times slower than
the host: the drive takes that much longer but is the same drive), the CAN traffic between
can_bridge and mock_vehicle on vcan0 through python-can's socketcan interface. A short route
(6 m, a 30 degree left turn of radius 20 m with 5 m clothoids, 6 m: 28 m); the passenger
starts cautious and asks for aggressive 2 s into the drive, by the preference node's parameter
service; the car stops at the end. Asserted: the car completed the route and came to rest at
its end, the new preference took effect (a new plan), and the car's accelerations stayed inside
the OPM in force (cautious, then the more lenient of the two until the new plan took over,
then aggressive) with a lateral error under 5 cm.

For the VM (docs/vcan.md, "The drive in the VM"): the nodes are forked from one process that
has imported them all (run_drive preload), all at the same priority, the planner builds its
NLPs when a plan needs them (prebuild_nlps false: all of them up front is minutes of emulated
CPU), the preference node, which has nothing on a clock but its /diagnostics, stays on the wall
clock (run_drive's default: each /clock is a Python callback), and mock_vehicle's wall-clock /diagnostics come every
2 s; a lockstep peer is taken as gone after 120 s of silence (a CI host can deschedule the VM
for long).
"""
from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import pytest

from vcan_env import IFACE, require_vcan  # (test/vcan, on sys.path)

require_vcan()

from opm_control.tools.closed_loop import run_drive, write_turn_route  # noqa: E402

# In VCAN_TEST_CMD (Makefile.vcan): it fails here, with the nodes' logs, before the harness's
# VCAN_TIMEOUT (840 s) kills the VM.
pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.closed_loop,
              pytest.mark.timeout(760)]

MIN_ACCEL_PCT = 99.0
MAX_LATERAL_M = 0.05
#: Every node of the stack, each a process of its own.
STACK = ("mock_vehicle", "controller", "can_bridge", "planner", "lane_change", "preference")


def _keep_logs(work: Path) -> None:
    """The nodes' logs and the result, to the harness's io folder (back on the host:
    out/vcan/runs/<id>/io/drive/), when run by it."""
    io = os.environ.get("VCAN_IO")
    if not io or not work.is_dir():
        return
    dst = Path(io) / "drive"
    dst.mkdir(parents=True, exist_ok=True)
    for f in list(work.glob("*.log")) + list(work.glob("*.json")):
        shutil.copy(f, dst / f.name)


def test_stack_drives_a_short_route_on_vcan0_with_a_change_of_preference(tmp_path):
    t_start = time.monotonic()

    def log(msg: str) -> None:
        print(f"[{time.monotonic() - t_start:7.1f} s, load {os.getloadavg()[0]:.1f}] {msg}",
              flush=True)

    route = write_turn_route(tmp_path / "turn_28m.csv", straight_m=6.0, radius_m=20.0,
                             clothoid_m=5.0, angle_deg=30.0)
    try:
        res = run_drive(route, "cautious", preference_change=(2.0, "aggressive"),
                        bus={"interface": "socketcan", "channel": IFACE}, netns=False,
                        sim_time=True, lockstep_timeout_s=120.0, start_timeout_s=400.0,
                        timeout_s=600.0, work_dir=tmp_path / "drive", name="vcan0-drive",
                        preload=True, priority=False, lane_change_node=True, node_params={
                            "planner": {"prebuild_nlps": "false"},
                            "mock_vehicle": {"diagnostics_period": "2.0"}}, log=log)
    finally:
        _keep_logs(tmp_path / "drive")
    log("drive over")
    shown = {k: v for k, v in res.items() if k not in ("opm",)}
    print(json.dumps(shown, indent=1, default=str))
    where = f"(logs in {res['work_dir']}; from the VM, in out/vcan/runs/<id>/io/drive/)"
    assert res["bus"] == f"socketcan {IFACE}"
    assert sorted(res["nodes"]) == sorted(STACK), res["nodes"]
    assert res["outcome"] == "rest_at_end", f"{res['outcome']}; {res.get('events')} {where}"
    assert res["reached_end"] and abs(res["end_error_m"]) < 1.0, (res["end_error_m"], where)
    assert not any(res["lockstep_timeouts_driving"].values()), res["lockstep_timeouts_driving"]
    change = res["preference_change"]
    assert change["new_plan"], f"no new plan after the change of preference {where}"
    for seg in res["opm_segments"]:
        if seg["samples"]:
            assert seg["accel_compliance_pct"] >= MIN_ACCEL_PCT, (seg, where)
    assert res["accel_compliance_pct"] >= MIN_ACCEL_PCT, (res["accel_violations"], where)
    # (the jerk: the departure and the standstill miss it, see test/test_closed_loop.py)
    assert res["lateral_error_max_m"] <= MAX_LATERAL_M, (res["lateral_error_max_m"], where)
