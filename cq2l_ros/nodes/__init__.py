"""rclpy nodes: thin adapters between DDS messages and the numpy core."""
