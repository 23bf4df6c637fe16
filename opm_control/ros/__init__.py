"""ROS 2 adapters: message conversion, QoS profiles and the node runner. Imports rclpy."""
