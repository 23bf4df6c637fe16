"""One thin rclpy node per executable; see docs/nodes.md."""
