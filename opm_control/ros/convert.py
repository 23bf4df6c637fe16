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
#: The one "joint" of a planned trajectory: the point the controller tracks (the CG).
TRAJECTORY_JOINT = "base_link"


def yaw_to_quaternion(yaw: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))


def quaternion_to_yaw(q: Quaternion) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _duration(t: float) -> Duration:
    # (whole nanoseconds first: a fraction that rounds up to 1e9 ns carries into sec, not
    # back to 0 ns of the same second, a second early)
    sec, nanosec = divmod(int(round(t * 1e9)), 1_000_000_000)
    return Duration(sec=int(sec), nanosec=int(nanosec))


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


# -- vehicle: commands, CAN feedback, odometry, ground truth ---------------------------------
# (the can_bridge and mock_vehicle nodes; docs/nodes.md#can_bridge, #mock_vehicle)
from builtin_interfaces.msg import Time  # noqa: E402
from geometry_msgs.msg import AccelStamped, TwistStamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from sensor_msgs.msg import Imu, JointState  # noqa: E402

from ..can.records import ImuFeedback, MdpsStatus, SteeringAngle  # noqa: E402
from ..can.safety import ControlCommand  # noqa: E402

#: Joint names of /control/command, values in ``position``: road-wheel angle (rad, + left),
#: throttle and brake (0..1); optionally the acceleration the controller expects (m/s^2).
COMMAND_JOINTS = ("steering_angle", "throttle", "brake")
COMMAND_ACCEL = "accel"
#: The one joint of /vehicle/steering: position road-wheel angle (rad), velocity its rate
#: (rad/s, magnitude: the SAS sends no sign), effort the driver's column torque (Nm).
STEERING_JOINT = "steering_angle"
#: Joints of /vehicle/pedals, values in ``position``: the actuator positions the car reports
#: (THROTTLE_STATUS, BRAKE_STATUS), fractions 0..1.
PEDAL_JOINTS = ("throttle", "brake")
#: Covariance of a value that is not measured (REP 145 uses -1 for orientation only).
UNKNOWN_VARIANCE = 1e6


def time_msg(seconds: float) -> Time:
    sec = math.floor(seconds)
    return Time(sec=int(sec), nanosec=min(int(round((seconds - sec) * 1e9)), 999_999_999))


def time_from_msg(stamp: Time) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def time_ns_from_msg(stamp: Time) -> int:
    """A stamp as integer nanoseconds (exact: the closed loop's key of a sample)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def command_to_msg(steering_angle: float, throttle: float, brake: float,
                   accel: float | None = None, stamp: Time | None = None) -> JointState:
    msg = JointState()
    if stamp is not None:
        msg.header.stamp = stamp
    msg.name = list(COMMAND_JOINTS) + ([COMMAND_ACCEL] if accel is not None else [])
    msg.position = [float(steering_angle), float(throttle), float(brake)] + (
        [float(accel)] if accel is not None else [])
    return msg


def _joints(msg: JointState, what: str, needed, note: str = "") -> dict[str, float]:
    """name -> position of a JointState; ValueError if names and positions differ in length
    or a needed joint is missing."""
    names, values = list(msg.name), list(msg.position)
    if len(names) != len(values):
        raise ValueError(f"{what}: {len(names)} names but {len(values)} positions")
    by_name = dict(zip(names, values))
    missing = [n for n in needed if n not in by_name]
    if missing:
        raise ValueError(f"{what}: missing joints {missing} (need {list(needed)}{note})")
    return by_name


def command_from_msg(msg: JointState, timestamp: float) -> ControlCommand:
    """The controller's command; ``timestamp`` is when it was received (the bridge's clock).
    Raises ValueError if a joint is missing or names and positions differ in length;
    non-finite values pass through (the safety layer ignores such a command)."""
    by_name = _joints(msg, "command", COMMAND_JOINTS, f", optional {COMMAND_ACCEL!r}")
    accel = by_name.get(COMMAND_ACCEL)
    return ControlCommand(float(by_name["steering_angle"]), float(by_name["throttle"]),
                          float(by_name["brake"]), float(timestamp),
                          None if accel is None else float(accel))


def twist_msg(speed: float, yaw_rate: float, stamp: Time, frame_id: str) -> TwistStamped:
    """/vehicle/twist: speed from the wheel speeds (m/s, body x), yaw rate from the ESC."""
    msg = TwistStamped()
    msg.header.stamp, msg.header.frame_id = stamp, frame_id
    msg.twist.linear.x = float(speed)
    msg.twist.angular.z = float(yaw_rate)
    return msg


def imu_msg(imu: ImuFeedback, stamp: Time, frame_id: str, accel_std: float = 0.0,
            yaw_rate_std: float = 0.0) -> Imu:
    """/vehicle/imu from ESP12: linear_acceleration x, y (body, m/s^2), angular_velocity z
    (rad/s). Orientation is not measured (covariance[0] = -1); nor are a_z and the roll and
    pitch rates (0 with UNKNOWN_VARIANCE). An invalid signal gets UNKNOWN_VARIANCE too."""
    msg = Imu()
    msg.header.stamp, msg.header.frame_id = stamp, frame_id
    msg.orientation_covariance[0] = -1.0
    msg.linear_acceleration.x = float(imu.a_x)
    msg.linear_acceleration.y = float(imu.a_y)
    msg.angular_velocity.z = float(imu.yaw_rate)
    a_var, r_var = accel_std ** 2, yaw_rate_std ** 2
    msg.linear_acceleration_covariance[0] = a_var if imu.a_x_valid else UNKNOWN_VARIANCE
    msg.linear_acceleration_covariance[4] = a_var if imu.a_y_valid else UNKNOWN_VARIANCE
    msg.linear_acceleration_covariance[8] = UNKNOWN_VARIANCE
    msg.angular_velocity_covariance[0] = UNKNOWN_VARIANCE
    msg.angular_velocity_covariance[4] = UNKNOWN_VARIANCE
    msg.angular_velocity_covariance[8] = r_var if imu.yaw_rate_valid else UNKNOWN_VARIANCE
    return msg


def steering_msg(angle: SteeringAngle, mdps: MdpsStatus | None, stamp: Time) -> JointState:
    """/vehicle/steering: one joint STEERING_JOINT (see there)."""
    msg = JointState()
    msg.header.stamp = stamp
    msg.name = [STEERING_JOINT]
    msg.position = [float(angle.road_wheel_angle)]
    msg.velocity = [float(angle.road_wheel_rate)]
    msg.effort = [float(mdps.driver_torque) if mdps is not None else 0.0]
    return msg


def pedals_msg(throttle: float, brake: float, stamp: Time) -> JointState:
    """/vehicle/pedals: joints PEDAL_JOINTS (see there); ``stamp`` the time the newer of the
    two feedback records was accepted."""
    msg = JointState()
    msg.header.stamp = stamp
    msg.name = list(PEDAL_JOINTS)
    msg.position = [float(throttle), float(brake)]
    return msg


def _diag(values: list[float]) -> list[float]:
    out = [0.0] * 36
    for i, v in enumerate(values):
        out[7 * i] = float(v)
    return out


def ground_truth_msg(state, stamp: Time, world_frame: str, base_frame: str) -> Odometry:
    """/sim/ground_truth from a vehicle.VehicleState: pose (x, y, yaw) in world_frame, twist
    (vx, vy, yaw rate) in base_frame (body, at the CG), exact: covariances zero."""
    msg = Odometry()
    msg.header.stamp, msg.header.frame_id = stamp, world_frame
    msg.child_frame_id = base_frame
    msg.pose.pose.position.x, msg.pose.pose.position.y = float(state.x), float(state.y)
    msg.pose.pose.orientation = yaw_to_quaternion(float(state.yaw))
    msg.twist.twist.linear.x, msg.twist.twist.linear.y = float(state.vx), float(state.vy)
    msg.twist.twist.angular.z = float(state.yaw_rate)
    return msg


def pose_msg(reading, stamp: Time, world_frame: str, base_frame: str, position_std: float,
             yaw_std: float, speed_std: float, yaw_rate_std: float) -> Odometry:
    """/localization/odometry from a vehicle.PoseReading (the GNSS/INS stand-in); the
    covariances are the configured noise (z, roll, pitch: UNKNOWN_VARIANCE)."""
    msg = Odometry()
    msg.header.stamp, msg.header.frame_id = stamp, world_frame
    msg.child_frame_id = base_frame
    msg.pose.pose.position.x, msg.pose.pose.position.y = float(reading.x), float(reading.y)
    msg.pose.pose.orientation = yaw_to_quaternion(float(reading.yaw))
    msg.pose.covariance = _diag([position_std ** 2, position_std ** 2, UNKNOWN_VARIANCE,
                                 UNKNOWN_VARIANCE, UNKNOWN_VARIANCE, yaw_std ** 2])
    msg.twist.twist.linear.x, msg.twist.twist.linear.y = float(reading.vx), float(reading.vy)
    msg.twist.twist.angular.z = float(reading.yaw_rate)
    msg.twist.covariance = _diag([speed_std ** 2, speed_std ** 2, UNKNOWN_VARIANCE,
                                  UNKNOWN_VARIANCE, UNKNOWN_VARIANCE, yaw_rate_std ** 2])
    return msg


def accel_msg(state, stamp: Time, base_frame: str, yaw_accel: float = 0.0) -> AccelStamped:
    """/sim/ground_truth_accel: true a_x, a_y (body, m/s^2, what an IMU at the CG measures,
    centripetal terms included) in accel.linear; yaw acceleration (rad/s^2) in angular.z."""
    msg = AccelStamped()
    msg.header.stamp, msg.header.frame_id = stamp, base_frame
    msg.accel.linear.x, msg.accel.linear.y = float(state.a_x), float(state.a_y)
    msg.accel.angular.z = float(yaw_accel)
    return msg


def jerk_msg(state, stamp: Time, base_frame: str) -> AccelStamped:
    """/sim/ground_truth_jerk: true j_x, j_y (body, m/s^3, the time derivatives of a_x, a_y)
    carried in accel.linear of an AccelStamped (the units are m/s^3, not m/s^2)."""
    msg = AccelStamped()
    msg.header.stamp, msg.header.frame_id = stamp, base_frame
    msg.accel.linear.x, msg.accel.linear.y = float(state.j_x), float(state.j_y)
    return msg


# -- controller: reading the vehicle topics, publishing the estimates -------------------------
def odometry_from_msg(msg: Odometry) -> tuple[float, float, float, float, float, float, float]:
    """(stamp s, x, y, yaw, v_x, v_y, yaw rate) of /localization/odometry (the twist in the
    body frame, child_frame_id, as REP 105 has it)."""
    tw = msg.twist.twist
    return (time_from_msg(msg.header.stamp), msg.pose.pose.position.x,
            msg.pose.pose.position.y, quaternion_to_yaw(msg.pose.pose.orientation),
            tw.linear.x, tw.linear.y, tw.angular.z)


def imu_from_msg(msg: Imu) -> tuple[float, float, float, float]:
    """(stamp s, a_x, a_y, yaw rate) of /vehicle/imu."""
    return (time_from_msg(msg.header.stamp), msg.linear_acceleration.x,
            msg.linear_acceleration.y, msg.angular_velocity.z)


def twist_from_msg(msg: TwistStamped) -> tuple[float, float]:
    """(stamp s, speed from the wheel speeds) of /vehicle/twist."""
    return time_from_msg(msg.header.stamp), msg.twist.linear.x


def steering_from_msg(msg: JointState) -> tuple[float, float]:
    """(stamp s, road-wheel angle rad) of /vehicle/steering; ValueError if the joint is
    missing."""
    names = list(msg.name)
    if STEERING_JOINT not in names or len(msg.position) != len(names):
        raise ValueError(f"steering: no {STEERING_JOINT!r} joint with a position in {names}")
    return time_from_msg(msg.header.stamp), float(msg.position[names.index(STEERING_JOINT)])


def pedals_from_msg(msg: JointState) -> tuple[float, float, float]:
    """(stamp s, throttle, brake) of /vehicle/pedals. Raises ValueError, with the reason, if
    a joint is missing, names and positions differ in length, or a position is not a finite
    fraction in [0, 1]."""
    by_name = _joints(msg, "pedals", PEDAL_JOINTS)
    out = []
    for name in PEDAL_JOINTS:
        v = float(by_name[name])
        if not math.isfinite(v):
            raise ValueError(f"pedals: {name} is not finite ({v})")
        if not 0.0 <= v <= 1.0:
            raise ValueError(f"pedals: {name} {v:g} outside [0, 1]")
        out.append(v)
    return time_from_msg(msg.header.stamp), out[0], out[1]


def _planar_msg(x: float, y: float, stamp: Time, base_frame: str) -> AccelStamped:
    msg = AccelStamped()
    msg.header.stamp, msg.header.frame_id = stamp, base_frame
    msg.accel.linear.x, msg.accel.linear.y = float(x), float(y)
    return msg


def estimate_accel_msg(est, stamp: Time, base_frame: str) -> AccelStamped:
    """/control/estimated_accel: the estimator's a_x, a_y (body, m/s^2) in accel.linear, as
    /sim/ground_truth_accel carries the truth."""
    return _planar_msg(est.a_x, est.a_y, stamp, base_frame)


def estimate_odometry_msg(est, stamp: Time, world_frame: str, base_frame: str) -> Odometry:
    """/control/estimated_odometry: the estimator's pose (x, y, yaw of the CG in world_frame)
    and body twist (v_x, v_y, yaw rate), laid out as /sim/ground_truth (no covariances)."""
    return ground_truth_msg(est, stamp, world_frame, base_frame)


def estimate_jerk_msg(est, stamp: Time, base_frame: str) -> AccelStamped:
    """/control/estimated_jerk: the estimator's j_x, j_y (m/s^3) in accel.linear, as
    /sim/ground_truth_jerk carries the truth."""
    return _planar_msg(est.j_x, est.j_y, stamp, base_frame)
