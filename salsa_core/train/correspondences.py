"""Corresponding voxels of two clouds of one place, from their relative pose."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from salsa_core.geometry import transform_points


def voxel_correspondences(xyz_a: np.ndarray, xyz_b: np.ndarray, T_a_b: np.ndarray, radius_m: float) -> np.ndarray:
    """Pair each voxel of b with its nearest voxel of a, when closer than ``radius_m`` after ``T_a_b``.

    Args:
        xyz_a: (Na, 3) float voxel positions of cloud a (m, a's frame).
        xyz_b: (Nb, 3) float voxel positions of cloud b (m, b's frame).
        T_a_b: (4, 4) float64 maps b-frame points into a's frame.
        radius_m: largest distance of a pair (m).

    Returns:
        (P, 2) int64 rows ``(index in a, index in b)``, at most one per voxel of b, sorted by b.
    """
    if len(xyz_a) == 0 or len(xyz_b) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    distance, nearest = cKDTree(np.asarray(xyz_a, dtype=np.float64)).query(
        transform_points(T_a_b, np.asarray(xyz_b, dtype=np.float64)), k=1, distance_upper_bound=radius_m
    )
    found = np.isfinite(distance)
    return np.stack([nearest[found], np.flatnonzero(found)], axis=1).astype(np.int64)
