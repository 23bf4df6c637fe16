"""The `lane_change` node as a separate process: the route on /planning/reference_path at start
(latched), refusals answered with their reason (no lane on that side, a change in progress, a
stale pose), an accepted change publishes a path from just behind the car whose end is one lane
over; /diagnostics counts them."""
import re
import threading
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from std_srvs.srv import Trigger

from opm_control import topics
from opm_control.ros.convert import path_to_xy, yaw_to_quaternion
from opm_control.ros.params import defaults
from opm_control.ros.qos import LATCHED, STREAM

from rosutil import Latest

pytestmark = pytest.mark.ros

LANE = 3.5
SRV_LEFT = f"/{topics.LANE_CHANGE_NODE}/{topics.CHANGE_LEFT[2:]}"
SRV_RIGHT = f"/{topics.LANE_CHANGE_NODE}/{topics.CHANGE_RIGHT[2:]}"


def write_straight(path, length=600.0):
    path.write_text("# x,y\n" + "\n".join(f"{x:.3f},0.000"
                                          for x in np.arange(0.0, length + 1e-9, 2.0)) + "\n")


class FakeOdometry:
    """/localization/odometry at 20 Hz from the test: the car at (x, y) heading east at v."""

    def __init__(self, client, x, v):
        self.client, self.x, self.v = client, x, v
        self.pub = client.node.create_publisher(Odometry, topics.ODOMETRY, STREAM)
        self.running = True
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while self.running:
            msg = Odometry()
            msg.header.stamp = self.client.node.get_clock().now().to_msg()
            msg.header.frame_id = "map"
            msg.pose.pose.position.x = float(self.x)
            msg.pose.pose.orientation = yaw_to_quaternion(0.0)
            msg.twist.twist.linear.x = float(self.v)
            self.pub.publish(msg)
            time.sleep(0.05)

    def stop(self):
        self.running = False
        self.thread.join(timeout=2.0)


def call(client, name):
    return client.call(Trigger, name, Trigger.Request(), timeout=30.0)


def test_path_at_start_refusals_and_an_accepted_change(procs, client, tmp_path):
    route = tmp_path / "straight.csv"
    write_straight(route)
    procs.node("preference", params={"state_file": str(tmp_path / "p.yaml"),
                                     "restore_last": "false", "preset": "cautious"})
    node = procs.node("lane_change", params={"route_file": str(route), "lanes": 2,
                                             "route_lane": 0, "lane_width": LANE})
    paths = Latest(client, PathMsg, topics.REFERENCE_PATH, LATCHED)
    diags = Latest(client, DiagnosticArray, topics.DIAGNOSTICS, 10)

    # at start: the route itself, latched (this subscriber joined after it was published)
    client.wait_for(lambda: len(paths) >= 1, timeout=60, what="the route at start")
    x0, y0 = path_to_xy(paths.last())
    assert x0[0] == pytest.approx(0.0, abs=0.05) and x0[-1] == pytest.approx(600.0, abs=0.05)
    assert np.abs(y0).max() < 1e-3
    assert paths.last().header.frame_id == "map"

    def status():
        if not len(diags):
            return {}
        for st in diags.last().status:
            if st.name == f"{topics.LANE_CHANGE_NODE}: lanes":
                return {"_message": st.message, **{v.key: v.value for v in st.values}}
        return {}

    # the OPM in, no pose yet: refused with the reason
    client.wait_for(lambda: status().get("_message") == "waiting for a pose", timeout=30,
                    what="the OPM at the lane_change node")
    res = call(client, SRV_LEFT)
    assert not res.success and res.message.startswith("no_pose"), res.message

    odom = FakeOdometry(client, x=150.0, v=10.0)
    try:
        client.wait_for(lambda: status().get("_message") == "in lane 0", timeout=30,
                        what="the pose at the lane_change node")
        # the route is the rightmost lane: nothing to the right
        res = call(client, SRV_RIGHT)
        assert not res.success
        assert res.message.startswith("no_lane: no lane to the right"), res.message
        assert len(paths) == 1                             # nothing published

        # to the left: accepted, a new path one lane over
        res = call(client, SRV_LEFT)
        assert res.success, res.message
        span = re.search(r"to lane 1: ([0-9.]+) m from s=([0-9.]+) m to s=([0-9.]+) m",
                         res.message)
        assert span, res.message
        length, s_start, s_end = (float(g) for g in span.groups())
        lead = max(defaults("lane_change")["min_lead_m"],
                   defaults("lane_change")["lead_time_s"] * 10.0)
        assert 50.0 < length < 120.0 and s_start == pytest.approx(150.0 + lead, abs=0.5)
        assert s_end == pytest.approx(s_start + length, abs=0.2)
        client.wait_for(lambda: len(paths) >= 2, timeout=15, what="the lane change path")
        x1, y1 = path_to_xy(paths.last())
        # from behind_m (10 m) behind the car, on the present lane, up to the manoeuvre
        # (lead_time_s ahead at 10 m/s) ...
        assert x1[0] == pytest.approx(140.0, abs=0.05) and abs(y1[0]) < 1e-6
        assert np.all(np.abs(y1[x1 <= s_start]) < 1e-6)
        # ... to the route's end, one lane width to the left from the manoeuvre's end on
        assert x1[-1] == pytest.approx(600.0, abs=0.05)
        assert y1[-1] == pytest.approx(LANE, abs=1e-6)
        np.testing.assert_allclose(y1[x1 >= s_end], LANE, atol=1e-6)
        assert np.all(np.abs(y1[(x1 > s_start + 1) & (x1 < s_end - 1)] - LANE / 2) < LANE / 2)

        # straight away again: a change is in progress
        res = call(client, SRV_RIGHT)
        assert not res.success and res.message.startswith("in_progress"), res.message
        # the car in lane 1 now: nothing more to the left
        res = call(client, SRV_LEFT)
        assert not res.success and res.message.startswith("no_lane"), res.message
    finally:
        odom.stop()

    # the pose goes stale
    time.sleep(1.0)
    res = call(client, SRV_RIGHT)
    assert not res.success and res.message.startswith("stale_pose"), res.message
    assert len(paths) == 2

    client.wait_for(lambda: status().get("accepted") == "1"
                    and status().get("last_refusal", "").startswith("stale_pose"),
                    timeout=15, what="counts on /diagnostics")
    kv = status()
    assert int(kv["refused"]) == 5, kv
    assert kv["lane"] == "1" and "lane change left" in kv["last_change"]
    assert float(kv["last_cpu_ms"]) > 0.0
    assert node.alive()
