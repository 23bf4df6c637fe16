"""ros2 launch opm_control opm_control.launch.py [params_file:=...]

Starts every node with config/params.yaml. The lane_change node is the route's source: it
publishes the route (and, on a lane change, the new path) on /planning/reference_path, so the
planner runs with route_file '' here. (ros2 launch needs a full ROS 2 Jazzy install; in the
venv, `make demo` starts the same processes.)
"""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

NODES = [("preference", "opm_preference"), ("planner", "planner"), ("lane_change", "lane_change"),
         ("controller", "controller"), ("can_bridge", "can_bridge"),
         ("mock_vehicle", "mock_vehicle")]
# parameters on top of the params file, by node
OVERRIDES = {"planner": {"route_file": ""}}


def generate_launch_description():
    default_params = os.path.join(get_package_share_directory("opm_control"), "config",
                                  "params.yaml")
    params = LaunchConfiguration("params_file")
    return LaunchDescription([
        DeclareLaunchArgument("params_file", default_value=default_params,
                              description="parameters YAML for every node"),
        *[Node(package="opm_control", executable=exe, name=name,
               parameters=[params, OVERRIDES.get(exe, {})], output="screen", emulate_tty=True)
          for exe, name in NODES],
    ])
