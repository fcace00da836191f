"""Merging consecutive registered scans into one cloud in the newest scan's sensor frame.

A forward-looking non-repetitive scanner (Livox style) covers only part of its field of view in
one sweep, and a different part in the next, so two sweeps from the same place can look unlike.
Merging the last few sweeps through their poses gives a cloud that covers the view, which is
what a keyframe descriptor should see. One sweep (the default) leaves a spinning LiDAR's scan as
it is.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

import numpy as np

from salsa_core.geometry import as_transform, invert_transform, transform_points


def merge_into_frame(T_world_target: np.ndarray, clouds: Sequence[np.ndarray], T_world_clouds: Sequence[np.ndarray]) -> np.ndarray:
    """Map each cloud from its own sensor frame into the target frame and stack them.

    Args:
        T_world_target: (4, 4) pose of the target sensor frame in any common frame (world or odom).
        clouds: K arrays (M_k, 3) x, y, z in metres, each in its own sensor frame.
        T_world_clouds: K (4, 4) poses ``T_world_sensor_k`` in the same common frame.

    Returns:
        (sum M_k, 3) float64 points in the target frame, in the order of ``clouds``.

    Raises:
        ValueError: the counts differ, a cloud is not (M, 3) or a pose is not rigid.
    """
    if len(clouds) != len(T_world_clouds):
        raise ValueError(f"{len(clouds)} clouds but {len(T_world_clouds)} poses; give one pose per cloud")
    T_target_world = invert_transform(as_transform(T_world_target, "T_world_target"))
    parts = []
    for index, (cloud, T_world_cloud) in enumerate(zip(clouds, T_world_clouds)):
        cloud = np.asarray(cloud)
        if cloud.ndim != 2 or cloud.shape[1] != 3:
            raise ValueError(f"cloud {index} must have shape (M, 3), got {cloud.shape}")
        parts.append(transform_points(T_target_world @ as_transform(T_world_cloud, f"pose of cloud {index}"), cloud))
    if not parts:
        return np.zeros((0, 3))
    return np.concatenate(parts)


class RecentScans:
    """The last ``size`` registered scans with their odometry poses.

    Args:
        size: how many scans to keep (>= 1); 1 keeps only the newest, and :meth:`merged`
            returns it untouched.
    """

    def __init__(self, size: int) -> None:
        if size < 1:
            raise ValueError(f"size must be >= 1 scan, got {size}")
        self._scans: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=size)

    def __len__(self) -> int:
        return len(self._scans)

    def add(self, T_odom_sensor: np.ndarray, points: np.ndarray) -> None:
        """Keep a scan: (4, 4) odometry pose and (N, 3) deskewed sensor-frame points (m)."""
        self._scans.append((np.asarray(T_odom_sensor, dtype=np.float64), np.asarray(points)))

    def merged(self) -> np.ndarray:
        """(N, 3) the kept scans in the newest scan's sensor frame (metres), oldest first.

        Raises:
            ValueError: no scan was added.
        """
        if not self._scans:
            raise ValueError("no scan to merge; add() one first")
        T_newest, newest = self._scans[-1]
        if len(self._scans) == 1:
            return newest
        poses, clouds = zip(*self._scans)
        return merge_into_frame(T_newest, clouds, poses)
