"""salsa_ros: the rclpy layer around salsa_core."""
