"""salsa_core: the ROS-free LiDAR loop-closure core (odometry, SALSA descriptor, verification, pose graph)."""

__version__ = "0.1.0"
