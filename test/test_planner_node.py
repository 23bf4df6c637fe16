"""The `planner` node as a separate process: an OPM in, a trajectory out; a new OPM gives a
replan that continues the first one; a bad reference path keeps the last good trajectory."""
import threading

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Path as PathMsg
from rcl_interfaces.srv import SetParametersAtomically
from rclpy.parameter import Parameter
from trajectory_msgs.msg import MultiDOFJointTrajectory

from opm_control import topics
from opm_control.opm import preset
from opm_control.ros.convert import trajectory_arrays, xy_to_path
from opm_control.ros.qos import LATCHED

pytestmark = pytest.mark.ros


def write_route(path, length=300.0, radius=40.0):
    """A straight, a 90 degree left turn, a straight: x,y every 2 m."""
    pts = [(x, 0.0) for x in np.arange(0.0, length / 2, 2.0)]
    for a in np.linspace(0.0, np.pi / 2, 32)[1:]:
        pts.append((length / 2 + radius * np.sin(a), radius * (1 - np.cos(a))))
    x_end, y_end = pts[-1]
    pts += [(x_end, y_end + d) for d in np.arange(2.0, length / 2, 2.0)]
    path.write_text("# x,y\n" + "\n".join(f"{x:.3f},{y:.3f}" for x, y in pts) + "\n")


class Latest:
    def __init__(self, client, msg_type, topic, qos):
        self.lock = threading.Lock()
        self.msgs = []
        client.node.create_subscription(msg_type, topic, self._on, qos)

    def _on(self, msg):
        with self.lock:
            self.msgs.append(msg)

    def __len__(self):
        with self.lock:
            return len(self.msgs)

    def last(self):
        with self.lock:
            return self.msgs[-1]


def held(arr, opm, tol=0.01):
    """Every planned sample inside the OPM box (1 % slack for the message's float rounding)."""
    assert arr["a_x"].max() <= opm.a_x_max * (1 + tol)
    assert arr["a_x"].min() >= opm.a_x_min * (1 + tol)
    assert np.abs(arr["a_y"]).max() <= opm.a_y_max * (1 + tol)


def test_plan_replan_and_bad_path(procs, client, tmp_path):
    route = tmp_path / "route.csv"
    write_route(route)
    procs.node("preference", params={"state_file": str(tmp_path / "p.yaml"),
                                     "restore_last": "false", "preset": "cautious"})
    planner = procs.node("planner", params={"route_file": str(route)})
    traj = Latest(client, MultiDOFJointTrajectory, topics.TRAJECTORY, LATCHED)
    diags = Latest(client, DiagnosticArray, topics.DIAGNOSTICS, 10)
    client.wait_for(lambda: len(traj) >= 1, timeout=60, what="first trajectory")
    first = trajectory_arrays(traj.last())
    assert first["v"][0] == pytest.approx(0.0, abs=1e-6)        # from rest
    assert first["v"][-1] == pytest.approx(0.0, abs=0.05)       # to rest
    assert first["v"].max() > 5.0
    held(first, preset("cautious"))
    assert first["t"][-1] > 20.0

    # the passenger picks a sportier style while the plan runs: a continuous replan
    res = client.call(SetParametersAtomically, "/opm_preference/set_parameters_atomically",
                      SetParametersAtomically.Request(parameters=[
                          Parameter("preset", value="aggressive").to_parameter_msg()]))
    assert res.result.successful
    t_change = client.node.get_clock().now().nanoseconds
    client.wait_for(lambda: len(traj) >= 2, timeout=60, what="replan")
    msg = traj.last()
    second = trajectory_arrays(msg)
    held(second, preset("aggressive"))
    # it starts where the first plan had the car when the replan was made, at its speed and
    # acceleration (no step)
    t_from_first = (msg.header.stamp.sec * 1e9 + msg.header.stamp.nanosec
                    - (traj.msgs[0].header.stamp.sec * 1e9 + traj.msgs[0].header.stamp.nanosec)
                    ) * 1e-9
    assert 0.0 < t_from_first < (t_change - traj.msgs[0].header.stamp.sec * 1e9) * 1e-9 + 10
    v_then = np.interp(t_from_first, first["t"], first["v"])
    a_then = np.interp(t_from_first, first["t"], first["a_x"])
    x_then = np.interp(t_from_first, first["t"], first["x"])
    assert second["v"][0] == pytest.approx(v_then, abs=0.05)
    assert second["a_x"][0] == pytest.approx(a_then, abs=0.05)
    assert second["x"][0] == pytest.approx(x_then, abs=0.5)
    assert second["t"][-1] + t_from_first < first["t"][-1]        # sportier: sooner there

    # a reference path that cannot be planned on: refused, the last trajectory stays
    bad = xy_to_path([1.0, 1.0], [2.0, 2.0], [0.0, 0.0], msg.header.stamp, "map")
    pub = client.node.create_publisher(PathMsg, topics.REFERENCE_PATH, LATCHED)
    pub.publish(bad)

    def failure_reported():
        if not len(diags):
            return False
        kv = {v.key: v.value for v in diags.last().status[0].values}
        return kv.get("failures") == "1" and "reference path" in kv.get("last_error", "")

    client.wait_for(failure_reported, timeout=20, what="failure on /diagnostics")
    assert len(traj) == 2
    assert planner.alive()
