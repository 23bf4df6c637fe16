"""Every conversion between a ROS message and a core type lives here (docs/architecture.md)."""
from __future__ import annotations

import math

import numpy as np
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import (Pose, PoseStamped, Quaternion, Transform, Twist,
                               Vector3)
from nav_msgs.msg import Path
from std_msgs.msg import Float64MultiArray, MultiArrayDimension, String
from trajectory_msgs.msg import MultiDOFJointTrajectory, MultiDOFJointTrajectoryPoint

from ..opm import FIELDS, OPM

#: Label of the single dimension of an OPM message: names the values and their order.
OPM_LABEL = "opm:" + ",".join(FIELDS)


def opm_to_msg(opm: OPM) -> Float64MultiArray:
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=OPM_LABEL, size=len(FIELDS), stride=len(FIELDS))]
    msg.layout.data_offset = 0
    msg.data = [float(v) for v in opm.as_tuple()]
    return msg


def opm_from_msg(msg: Float64MultiArray) -> OPM:
    """The OPM in a message from opm_to_msg; raises ValueError (OPMError for bad values) if the
    layout is not the OPM layout, so a wrong publisher is caught, not misread."""
    dims = list(msg.layout.dim)
    if len(dims) != 1 or dims[0].label != OPM_LABEL or dims[0].size != len(FIELDS):
        raise ValueError(f"not an OPM message: layout {[(d.label, d.size) for d in dims]}, "
                         f"expected [({OPM_LABEL!r}, {len(FIELDS)})]")
    data = list(msg.data)[msg.layout.data_offset:]
    return OPM.from_sequence(data)


def string_msg(text: str) -> String:
    return String(data=text)


# -- planning -------------------------------------------------------------------------------
#: The one "joint" of a planned trajectory: the vehicle's reference point (rear axle centre).
TRAJECTORY_JOINT = "base_link"


def yaw_to_quaternion(yaw: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))


def quaternion_to_yaw(q: Quaternion) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _duration(t: float) -> Duration:
    sec = math.floor(t)
    return Duration(sec=int(sec), nanosec=int(round((t - sec) * 1e9)) % 1_000_000_000)


def profile_to_trajectory(profile, stamp, frame_id: str) -> MultiDOFJointTrajectory:
    """A planning.velocity.Profile as a MultiDOFJointTrajectory. Per point: transforms[0] the
    pose (x, y, yaw); velocities[0].linear.x the speed v, .angular.z the yaw rate v*kappa;
    accelerations[0].linear.x a_x, .linear.y a_y; time_from_start t - t[0]. header.stamp is
    the time at which the vehicle is at the first point."""
    msg = MultiDOFJointTrajectory()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    msg.joint_names = [TRAJECTORY_JOINT]
    t0 = float(profile.t[0])
    points = []
    for x, y, yaw, k, v, ax, ay, t in zip(profile.x, profile.y, profile.heading,
                                          profile.curvature, profile.v, profile.a_x,
                                          profile.a_y, profile.t):
        pt = MultiDOFJointTrajectoryPoint()
        pt.transforms = [Transform(translation=Vector3(x=float(x), y=float(y), z=0.0),
                                   rotation=yaw_to_quaternion(float(yaw)))]
        pt.velocities = [Twist(linear=Vector3(x=float(v)),
                               angular=Vector3(z=float(v * k)))]
        pt.accelerations = [Twist(linear=Vector3(x=float(ax), y=float(ay)))]
        pt.time_from_start = _duration(float(t) - t0)
        points.append(pt)
    msg.points = points
    return msg


def trajectory_arrays(msg: MultiDOFJointTrajectory) -> dict[str, np.ndarray]:
    """The arrays of a trajectory from profile_to_trajectory: x, y, yaw, v, yaw_rate, a_x, a_y,
    t (s from the first point). Raises ValueError for an empty or malformed message."""
    if list(msg.joint_names) != [TRAJECTORY_JOINT] or not msg.points:
        raise ValueError(f"not a planned trajectory: joints {list(msg.joint_names)}, "
                         f"{len(msg.points)} points")
    cols = {k: np.empty(len(msg.points)) for k in
            ("x", "y", "yaw", "v", "yaw_rate", "a_x", "a_y", "t")}
    for i, pt in enumerate(msg.points):
        if not (pt.transforms and pt.velocities and pt.accelerations):
            raise ValueError(f"trajectory point {i} lacks transform, velocity or acceleration")
        tr, vel, acc = pt.transforms[0], pt.velocities[0], pt.accelerations[0]
        cols["x"][i], cols["y"][i] = tr.translation.x, tr.translation.y
        cols["yaw"][i] = quaternion_to_yaw(tr.rotation)
        cols["v"][i], cols["yaw_rate"][i] = vel.linear.x, vel.angular.z
        cols["a_x"][i], cols["a_y"][i] = acc.linear.x, acc.linear.y
        cols["t"][i] = pt.time_from_start.sec + pt.time_from_start.nanosec * 1e-9
    return cols


def xy_to_path(x, y, yaw, stamp, frame_id: str) -> Path:
    msg = Path()
    msg.header.stamp = stamp
    msg.header.frame_id = frame_id
    poses = []
    for xi, yi, yi_yaw in zip(x, y, yaw):
        ps = PoseStamped()
        ps.header = msg.header
        ps.pose = Pose()
        ps.pose.position.x, ps.pose.position.y = float(xi), float(yi)
        ps.pose.orientation = yaw_to_quaternion(float(yi_yaw))
        poses.append(ps)
    msg.poses = poses
    return msg


def path_to_xy(msg: Path) -> tuple[np.ndarray, np.ndarray]:
    x = np.array([p.pose.position.x for p in msg.poses], dtype=float)
    y = np.array([p.pose.position.y for p in msg.poses], dtype=float)
    return x, y
