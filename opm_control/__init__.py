"""opm_control: Occupant's Preference Metric aware planning and control (Bae et al. 2019).

Core modules (opm, planning, control, vehicle, can) never import rclpy; the ROS adapters live
in opm_control.ros and opm_control.nodes.
"""
__version__ = "0.1.0"
