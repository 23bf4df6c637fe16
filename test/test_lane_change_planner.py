"""The planner node on a new reference path while the car drives (a lane change): the new plan
starts at the car's position on the new path with the car's speed and the last plan's
acceleration there (where the car is, not where the last plan's clock has it), holds the speed
through the manoeuvre inside the OPM, and ends one lane over at rest."""
import threading
import time

import numpy as np
import pytest
from nav_msgs.msg import Odometry
from nav_msgs.msg import Path as PathMsg
from trajectory_msgs.msg import MultiDOFJointTrajectory

from opm_control import topics
from opm_control.opm import preset
from opm_control.planning.lane_change import (LaneChangeConfig, LaneState, locate,
                                              plan_lane_change)
from opm_control.planning.route import Route
from opm_control.ros.convert import trajectory_arrays, xy_to_path, yaw_to_quaternion
from opm_control.ros.qos import LATCHED, STREAM

from rosutil import Latest

pytestmark = pytest.mark.ros


def test_new_path_while_driving_plans_from_the_cars_state(procs, client, tmp_path):
    opm = preset("cautious")
    procs.node("preference", params={"state_file": str(tmp_path / "p.yaml"),
                                     "restore_last": "false", "preset": "cautious"})
    procs.node("planner", params={"route_file": "''"})
    traj = Latest(client, MultiDOFJointTrajectory, topics.TRAJECTORY, LATCHED)
    pub_path = client.node.create_publisher(PathMsg, topics.REFERENCE_PATH, LATCHED)
    xs = np.arange(0.0, 600.0 + 1e-9, 1.0)
    stamp = client.node.get_clock().now().to_msg()
    pub_path.publish(xy_to_path(xs, np.zeros_like(xs), np.zeros_like(xs), stamp, "map"))
    client.wait_for(lambda: len(traj) >= 1, timeout=60, what="the plan on the route")
    first = trajectory_arrays(traj.last())
    assert first["v"][0] == pytest.approx(0.0, abs=1e-6)

    # the car is where the plan cruises (the plan's clock, with no odometry so far, has it a
    # few metres from the start, still accelerating)
    x_car = 250.0
    v_car = float(np.interp(x_car, first["x"], first["v"]))
    a_car = float(np.interp(x_car, first["x"], first["a_x"]))
    assert v_car > 13.0 and abs(a_car) < 0.02
    pub_odom = client.node.create_publisher(Odometry, topics.ODOMETRY, STREAM)
    running = True

    def odometry():
        while running:
            msg = Odometry()
            msg.header.stamp = client.node.get_clock().now().to_msg()
            msg.pose.pose.position.x = x_car
            msg.pose.pose.orientation = yaw_to_quaternion(0.0)
            msg.twist.twist.linear.x = v_car
            pub_odom.publish(msg)
            time.sleep(0.05)
    thread = threading.Thread(target=odometry, daemon=True)
    thread.start()
    try:
        time.sleep(0.5)
        # the lane change path, as the lane_change node makes it
        cfg = LaneChangeConfig()
        route = Route.from_polyline(xs, np.zeros_like(xs))
        change = plan_lane_change(route, LaneState.initial(cfg),
                                  locate(route, x_car, 0.0, 0.0, v_car), "left", opm, cfg)
        p = change.path
        pub_path.publish(xy_to_path(p.x, p.y, p.heading,
                                    client.node.get_clock().now().to_msg(), "map"))
        client.wait_for(lambda: len(traj) >= 2, timeout=60, what="the plan on the new path")
    finally:
        running = False
        thread.join(timeout=2.0)
    second = trajectory_arrays(traj.last())
    # from the car: its position, its speed, the last plan's acceleration where it is
    assert second["x"][0] == pytest.approx(x_car, abs=0.5)
    assert second["y"][0] == pytest.approx(0.0, abs=0.01)
    assert second["v"][0] == pytest.approx(v_car, abs=0.05)
    assert second["a_x"][0] == pytest.approx(a_car, abs=0.05)
    # through the manoeuvre at the car's speed, inside the OPM
    during = (second["x"] >= change.manoeuvre.s_start) & (second["x"] <= change.manoeuvre.s_end)
    assert during.sum() > 50
    assert second["v"][during].min() >= v_car - 0.1
    assert np.abs(second["a_y"][during]).max() <= (1 - cfg.margin) * opm.a_y_max * 1.02
    # to rest, one lane over
    assert second["y"][-1] == pytest.approx(cfg.lane_width, abs=0.01)
    assert second["v"][-1] == pytest.approx(0.0, abs=0.05)
