"""Topic, service and node names: the one place they are spelled (docs/architecture.md).

Nodes publish and subscribe with these names; remap them with --ros-args -r as usual.
"""

# Nodes
PREFERENCE_NODE = "opm_preference"
PLANNER_NODE = "planner"


def private(node: str, name: str) -> str:
    """The absolute name of a node's private name ("~/engage" on can_bridge:
    "/can_bridge/engage"), as a client elsewhere calls it (no namespace)."""
    return f"/{node}/{name[2:]}" if name.startswith("~/") else name

# The passenger's preference
OPM_ACTIVE = "/opm/active"                  # std_msgs/Float64MultiArray, transient_local
OPM_ACTIVE_PRESET = "/opm/active_preset"    # std_msgs/String, transient_local

# Planning
REFERENCE_PATH = "/planning/reference_path"     # nav_msgs/Path
TRAJECTORY = "/planning/trajectory"             # trajectory_msgs/MultiDOFJointTrajectory, latched
TRAJECTORY_PATH = "/planning/trajectory_path"   # nav_msgs/Path, for RViz

# Lane change (docs/nodes.md#lane_change): /lane_change/change_left, /lane_change/change_right
LANE_CHANGE_NODE = "lane_change"
CHANGE_LEFT = "~/change_left"                   # std_srvs/Trigger, on lane_change
CHANGE_RIGHT = "~/change_right"                 # std_srvs/Trigger, on lane_change

# Control and vehicle
CONTROL_COMMAND = "/control/command"            # sensor_msgs/JointState
VEHICLE_TWIST = "/vehicle/twist"                # geometry_msgs/TwistStamped
VEHICLE_IMU = "/vehicle/imu"                    # sensor_msgs/Imu
VEHICLE_STEERING = "/vehicle/steering"          # sensor_msgs/JointState
VEHICLE_PEDALS = "/vehicle/pedals"              # sensor_msgs/JointState: throttle, brake 0..1
ODOMETRY = "/localization/odometry"             # nav_msgs/Odometry
GROUND_TRUTH = "/sim/ground_truth"              # nav_msgs/Odometry

DIAGNOSTICS = "/diagnostics"                    # diagnostic_msgs/DiagnosticArray

# CAN bridge and mock vehicle (docs/nodes.md#can_bridge, #mock_vehicle)
CAN_BRIDGE_NODE = "can_bridge"
MOCK_VEHICLE_NODE = "mock_vehicle"
ENGAGE = "~/engage"                             # std_srvs/Trigger, on can_bridge
DISENGAGE = "~/disengage"                       # std_srvs/Trigger, on can_bridge
GROUND_TRUTH_ACCEL = "/sim/ground_truth_accel"  # geometry_msgs/AccelStamped: a_x, a_y (m/s^2)
GROUND_TRUTH_JERK = "/sim/ground_truth_jerk"    # geometry_msgs/AccelStamped: j_x, j_y (m/s^3)
CLOCK = "/clock"                                # rosgraph_msgs/Clock (mock_vehicle publish_clock)

# Controller (docs/nodes.md#controller)
ESTIMATED_ACCEL = "/control/estimated_accel"    # geometry_msgs/AccelStamped: a_x, a_y (m/s^2)
ESTIMATED_JERK = "/control/estimated_jerk"      # geometry_msgs/AccelStamped: j_x, j_y (m/s^3)
ESTIMATED_ODOMETRY = "/control/estimated_odometry"  # nav_msgs/Odometry: the estimator's state

# Recorded only (opm_control/ros/mcap_tap.py): the raw CAN frames can_bridge received and sent,
# can_msgs/msg/Frame on ros2_socketcan's topic names
RECORDED_CAN_RX = "/can/from_can_bus"
RECORDED_CAN_TX = "/can/to_can_bus"
