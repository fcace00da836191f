"""The node's outputs for the robot's body frame instead of the LiDAR's (parameters ``base_frame``,
``base_to_sensor``).

The pipeline tracks the LiDAR: its odometry frame is the sensor's pose at the first scan, and its
map frame that of the map's first keyframe. With a body frame B fixed to the robot and the LiDAR S
mounted at ``T_base_sensor``, REP-105's frames are the body's: odom is the body's pose at the first
scan, and map the body's at the map's first keyframe. Every pose then changes by conjugation,
``T_odomB_base = T_base_sensor @ T_odomS_sensor @ inv(T_base_sensor)`` (and so for map->odom and
map poses), and map-frame points by ``T_mapB_mapS = T_base_sensor``. The TF tree stays consistent:
``T_mapB_odomB @ T_odomB_base = T_mapB_base``.
"""

from __future__ import annotations

import numpy as np

from salsa_core.geometry import invert_transform, transform_points


class BodyFrame:
    """Converts the pipeline's sensor poses and points to the body frame's, and back.

    Args:
        T_base_sensor: (4, 4) pose of the LiDAR in the body frame; None = the outputs stay the
            LiDAR's (every method returns its input).
    """

    def __init__(self, T_base_sensor: np.ndarray | None):
        self._T = None if T_base_sensor is None else np.asarray(T_base_sensor, dtype=np.float64)
        self._T_inv = None if self._T is None else invert_transform(self._T)

    def pose(self, T_sensor: np.ndarray) -> np.ndarray:
        """(4, 4) a pipeline pose (``T_odomS_sensor``, ``T_mapS_sensor`` or ``T_mapS_odomS``) in the body's frames."""
        return T_sensor if self._T is None else self._T @ T_sensor @ self._T_inv

    def points(self, points_map_sensor: np.ndarray) -> np.ndarray:
        """(N, 3) points of the pipeline's map frame in the body's map frame (m)."""
        return points_map_sensor if self._T is None else transform_points(self._T, points_map_sensor)

    def sensor_pose(self, T_body: np.ndarray) -> np.ndarray:
        """(4, 4) ``T_mapB_base`` (e.g. an initial pose) as the pipeline's ``T_mapS_sensor``."""
        return T_body if self._T is None else self._T_inv @ T_body @ self._T
