"""The `planner` node as a separate process: an OPM in, a trajectory out; a new OPM gives a
replan stitched to the first one (the first plan up to replan_lookahead_s after the request,
then the new one); a bad reference path keeps the last good trajectory."""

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
from opm_control.ros.params import defaults
from opm_control.ros.qos import LATCHED

from rosutil import Latest

pytestmark = pytest.mark.ros


def write_route(path, length=300.0, radius=40.0):
    """A straight, a 90 degree left turn, a straight: x,y every 2 m."""
    pts = [(x, 0.0) for x in np.arange(0.0, length / 2, 2.0)]
    for a in np.linspace(0.0, np.pi / 2, 32)[1:]:
        pts.append((length / 2 + radius * np.sin(a), radius * (1 - np.cos(a))))
    x_end, y_end = pts[-1]
    pts += [(x_end, y_end + d) for d in np.arange(2.0, length / 2, 2.0)]
    path.write_text("# x,y\n" + "\n".join(f"{x:.3f},{y:.3f}" for x, y in pts) + "\n")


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
    # (the first plan comes after the node has built the NLPs of every size, about 3 s of CPU:
    # up to a minute of wall time on a machine at a load of 20)
    client.wait_for(lambda: len(traj) >= 1, timeout=150, what="first trajectory")
    first = trajectory_arrays(traj.last())
    assert first["v"][0] == pytest.approx(0.0, abs=1e-6)        # from rest
    assert first["v"][-1] == pytest.approx(0.0, abs=0.05)       # to rest
    assert first["v"].max() > 5.0
    held(first, preset("cautious"))
    assert first["t"][-1] > 20.0

    # the passenger picks a sportier style while the plan runs (no odometry here: the planner
    # has the car where the first plan has it by its clock): a replan stitched to the first
    # plan, which it continues without a step
    t1 = traj.msgs[0].header.stamp.sec * 1e9 + traj.msgs[0].header.stamp.nanosec
    client.wait_for(lambda: client.node.get_clock().now().nanoseconds - t1 > 3e9, timeout=10,
                    what="3 s of the first plan")
    t_change = client.node.get_clock().now().nanoseconds
    res = client.call(SetParametersAtomically, "/opm_preference/set_parameters_atomically",
                      SetParametersAtomically.Request(parameters=[
                          Parameter("preset", value="aggressive").to_parameter_msg()]))
    assert res.result.successful
    client.wait_for(lambda: len(traj) >= 2, timeout=60, what="replan")
    msg = traj.last()
    second = trajectory_arrays(msg)
    held(second, preset("aggressive"))

    def stitched_reported():
        if not len(diags):
            return False
        kv = {v.key: v.value for v in diags.last().status[0].values}
        return (kv.get("stitched") == "1" and kv.get("plans") == "2"
                and kv.get("latency_plan") == "2")

    client.wait_for(stitched_reported, timeout=20, what="the stitched replan on /diagnostics")
    kv = {v.key: v.value for v in diags.last().status[0].values}
    assert kv["seam_passed"] == "0" and kv["last_start"] == "stitch"
    # the lookahead is the parameter, or longer after slow plans (1.5 x the latency)
    lookahead = defaults("planner")["replan_lookahead_s"]
    assert lookahead > 0
    assert lookahead <= float(kv["lookahead_s"]) <= max(lookahead, 4.0)
    assert 0.0 < float(kv["replan_latency_s"]) < float(kv["lookahead_s"])
    # the planner's own times of this replan (node clock; the same system clock as ours):
    # the OPM arrived after we asked for it, the worker took it up, then published
    assert kv["latency_plan"] == "2" and kv["latency_request"] == "new OPM"
    t_arrived = float(kv["request_time"]) - t1 * 1e-9
    t_start = float(kv["start_time"]) - t1 * 1e-9
    t_published = float(kv["published_time"]) - t1 * 1e-9
    t_req = (t_change - t1) * 1e-9
    assert t_req < t_arrived <= t_start < t_published
    assert float(kv["latency_total_s"]) == pytest.approx(t_published - t_arrived, abs=2e-3)
    # every NLP was built at start-up: the replan neither built one nor waited for one
    assert float(kv["latency_build_s"]) == 0.0 and float(kv["latency_wait_prebuild_s"]) == 0.0

    # its stamp is the time the car is at its first point, a point of the first plan just
    # behind the car (1 m, at the sample at or before) when the replan was solved: so it is
    # the first plan's time of that point, and that point is 1 m (plus at most a sample)
    # behind where the first plan has the car between the start of the replan and its
    # publication (no odometry: the planner has the car where the first plan has it by its
    # clock)
    t_from_first = (msg.header.stamp.sec * 1e9 + msg.header.stamp.nanosec - t1) * 1e-9
    i0 = int(np.argmin(np.abs(first["t"] - t_from_first)))
    assert first["t"][i0] == pytest.approx(t_from_first, abs=1e-6)
    assert second["x"][0] == pytest.approx(first["x"][i0], abs=1e-6)
    s_first = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(first["x"]),
                                                        np.diff(first["y"])))])
    s_point = s_first[i0]
    s_car_start, s_car_published = np.interp([t_start, t_published], first["t"], s_first)
    ds = float(np.max(np.diff(s_first)))
    assert s_car_start - 1.0 - ds - 1e-3 <= s_point <= s_car_published - 1.0 + 1e-3
    # up to the seam, where the first plan has the car the lookahead after the start of the
    # replan, it is the first plan (same speed, acceleration and time); after it the
    # sportier plan
    t_seam = t_start + float(kv["lookahead_s"])
    before = second["t"] + t_from_first < t_seam - 0.05
    # all of the first plan's samples from the first point to the seam (one within 0.3 m of
    # the seam may be left out), at least the first point and the one behind the car
    n_prefix = int(np.sum((first["t"] >= t_from_first - 1e-6) & (first["t"] < t_seam - 0.05)))
    assert before.sum() >= max(n_prefix - 1, 2)
    for col in ("x", "v", "a_x"):
        np.testing.assert_allclose(second[col][before], np.interp(
            second["t"][before] + t_from_first, first["t"], first[col]), atol=0.02)
    after = second["t"] + t_from_first > t_seam + 0.5
    assert np.any(np.abs(second["v"][after] - np.interp(
        second["t"][after] + t_from_first, first["t"], first["v"])) > 0.1)
    # no step anywhere, the seam included: speed and acceleration change within the
    # (more lenient) aggressive limits from point to point
    dt = np.diff(second["t"])
    assert np.all(dt > 0)
    agg = preset("aggressive")
    a_meas = np.diff(second["v"]) / dt
    assert agg.a_x_min * 1.05 < a_meas.min() and a_meas.max() < agg.a_x_max * 1.05
    assert np.max(np.abs(np.diff(second["a_x"]) / dt)) < agg.j_x_max * 1.05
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

    # a reference path with a right-angle corner the car cannot turn within 0.5 m: rounded to
    # the turning circle, planned, and the corner's figures on /diagnostics
    lx = np.concatenate([np.arange(0.0, 100.0, 2.0), np.full(50, 100.0)])
    ly = np.concatenate([np.zeros(50), np.arange(0.0, 100.0, 2.0)])
    pub.publish(xy_to_path(lx, ly, np.zeros_like(lx), msg.header.stamp, "map"))

    def corner_reported():
        if not len(diags):
            return False
        kv = {v.key: v.value for v in diags.last().status[0].values}
        return kv.get("route_corners") == "1" and "corner_0" in kv

    client.wait_for(corner_reported, timeout=30, what="the rounded corner on /diagnostics")
    kv = {v.key: v.value for v in diags.last().status[0].values}
    fields = dict(f.split("=") for f in kv["corner_0"].split())
    assert float(fields["x"]) == pytest.approx(100.0) and float(fields["y"]) == pytest.approx(0.0)
    assert float(fields["radius_m"]) >= float(kv["turning_radius_m"])
    assert 2.0 < float(fields["deviation_m"]) <= defaults("planner")["max_corner_deviation_m"]
    assert float(kv["route_max_deviation_m"]) <= 0.5
    client.wait_for(lambda: len(traj) >= 3, timeout=60, what="a plan on the cornered path")
    third = trajectory_arrays(traj.last())
    # the plan goes round the corner no tighter than the car can turn
    yaw_rate_over_v = np.abs(third["yaw_rate"]) / np.maximum(third["v"], 0.5)
    assert yaw_rate_over_v[third["v"] > 0.5].max() <= 1.0 / float(kv["turning_radius_m"]) * 1.05

    # a new route by the writable route_file: a file that is missing or not a route, or an
    # empty name, is refused with the reason (the last trajectory stays); a good one is
    # planned on at once, with its speed limit
    def set_route(value):
        return client.call(SetParametersAtomically, "/planner/set_parameters_atomically",
                           SetParametersAtomically.Request(parameters=[
                               Parameter("route_file", value=value).to_parameter_msg()])).result

    res = set_route(str(tmp_path / "missing.csv"))
    assert not res.successful and "missing.csv" in res.reason
    res = set_route("")
    assert not res.successful and "route in use stays" in res.reason
    garbage = tmp_path / "garbage.csv"          # read, but no route
    garbage.write_text("x,y\nnot,numbers\n")
    res = set_route(str(garbage))
    assert not res.successful and "garbage.csv" in res.reason, res.reason
    limited = tmp_path / "limited.csv"
    xs = np.arange(0.0, 250.0, 2.0)
    limited.write_text("# x,y,speed_limit\n" + "".join(f"{x:.1f},0.0,6.0\n" for x in xs))
    plans = len(traj)
    assert plans == 3 and planner.alive()
    res = set_route(str(limited))
    assert res.successful, res.reason
    client.wait_for(lambda: len(traj) > plans, timeout=60, what="a plan on the new route_file")
    fourth = trajectory_arrays(traj.last())
    assert fourth["x"][-1] == pytest.approx(xs[-1], abs=1.0)
    assert np.all(np.abs(fourth["y"]) < 1e-6)
    # within the planner tests' 0.5 % (test_planning_velocity.TOL, as in the issue): a plan
    # stitched at another instant has been measured at 6.0014 m/s, 0.023 % over
    assert fourth["v"].max() <= 6.0 * 1.005 and fourth["v"].max() > 5.0
