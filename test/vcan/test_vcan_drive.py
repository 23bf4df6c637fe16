"""The whole stack against a real vcan0 (issue 5), run by `make test-vcan`: in the qemu VM of
.ci/vcan/ (or natively on a host that has vcan0 up).

preference, planner, controller, can_bridge and mock_vehicle run as separate processes, all on
mock_vehicle's simulated time in lockstep (the VM emulates the CPU, about 35 times slower than
the host: the drive takes that much longer but is the same drive), the CAN traffic between
can_bridge and mock_vehicle on vcan0 through python-can's socketcan interface. A short route
(15 m, a 45 degree left turn of radius 20 m, 15 m: 46 m); the passenger starts cautious and
asks for aggressive 3 s into the drive, by the preference node's parameter service. Asserted:
the car completed the route and came to rest at its end, the new preference took effect (a
new plan), and the car's accelerations stayed inside the OPM in force (cautious, then the more
lenient of the two until the new plan took over, then aggressive) with a lateral error under
5 cm.
"""
from __future__ import annotations

import json

import pytest

from vcan_env import IFACE, require_vcan  # (test/vcan, on sys.path)

require_vcan()

from opm_control.tools.closed_loop import run_drive, write_turn_route  # noqa: E402

# Not yet in VCAN_TEST_CMD: the drive on simulated time is not repeatable yet (see
# test/test_closed_loop.py); run it with make vcan-run CMD='python -m pytest -s test/vcan'.
pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.closed_loop,
              pytest.mark.timeout(1500)]

MIN_ACCEL_PCT = 99.0
MAX_LATERAL_M = 0.05


def test_stack_drives_a_short_route_on_vcan0_with_a_change_of_preference(tmp_path):
    route = write_turn_route(tmp_path / "turn_46m.csv", straight_m=15.0, radius_m=20.0,
                             clothoid_m=5.0, angle_deg=45.0)
    res = run_drive(route, "cautious", preference_change=(3.0, "aggressive"),
                    bus={"interface": "socketcan", "channel": IFACE}, netns=False,
                    sim_time=True, lockstep_timeout_s=30.0, start_timeout_s=900.0,
                    timeout_s=1500.0, work_dir=tmp_path / "drive", name="vcan0-drive",
                    log=print)
    shown = {k: v for k, v in res.items() if k not in ("opm",)}
    print(json.dumps(shown, indent=1, default=str))
    where = f"(logs in {res['work_dir']})"
    assert res["bus"] == f"socketcan {IFACE}"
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
