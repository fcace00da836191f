"""Hand-crafted local features (FPFH, Rusu et al. 2009), vectorised with scipy cKDTree.

A stand-in for SALSA's learned local features where no trained model is available (benchmarks,
tests): rotation invariant, 33-d (three 11-bin histograms of the Darboux-frame angles between a
point's normal and its neighbours' normals, each histogram summing to 1).
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.spatial import cKDTree

from salsa_core.verification.icp import estimate_normals

FPFH_BINS = 11  # bins per angle histogram (PCL's choice); features have 3 * FPFH_BINS dims


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (P, 3) arrays (faster than np.cross for many short rows)."""
    return np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2], a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)


def _unit(vectors: np.ndarray) -> np.ndarray:
    return vectors / np.maximum(np.linalg.norm(vectors, axis=1, keepdims=True), 1e-12)


def _angle_bins(normals: np.ndarray, points: np.ndarray, source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(P, 3) int bins of the (alpha, phi, theta) angles of the pairs (source -> target)."""
    offset = _unit(points[target] - points[source])
    u = normals[source]
    n_t = normals[target]
    v = _unit(_cross(u, offset))
    w = _cross(u, v)
    alpha = (v * n_t).sum(axis=1)  # [-1, 1]
    phi = (u * offset).sum(axis=1)  # [-1, 1]
    theta = np.arctan2((w * n_t).sum(axis=1), (u * n_t).sum(axis=1))  # [-pi, pi]
    scaled = np.stack([(alpha + 1.0) / 2.0, (phi + 1.0) / 2.0, (theta + np.pi) / (2.0 * np.pi)], axis=1)
    return np.clip((scaled * FPFH_BINS).astype(np.int64), 0, FPFH_BINS - 1)


def fpfh_features(points: np.ndarray, radius_m: float = 2.0, normal_neighbours: int = 10, max_neighbours: int = 32) -> np.ndarray:
    """FPFH descriptor of every point of a (voxel-downsampled) cloud.

    Args:
        points: (M, 3) float points, sensor frame, metres (normals are oriented toward the
            sensor at the origin so that both scans of a place agree on their sign).
        radius_m: feature support radius (m), typically 4-5 voxel sizes.
        normal_neighbours: k nearest neighbours used for each normal.
        max_neighbours: neighbours within ``radius_m`` used at most per point.

    Returns:
        (M, 33) float32 features; a point without neighbours gets zeros.
    """
    points = np.asarray(points, dtype=np.float64)
    count = points.shape[0]
    if count < 3:
        return np.zeros((count, 3 * FPFH_BINS), dtype=np.float32)
    tree = cKDTree(points)
    normals = estimate_normals(points, tree, normal_neighbours)
    normals *= np.where(np.einsum("ij,ij->i", normals, points) > 0.0, -1.0, 1.0)[:, None]
    distance, index = tree.query(points, k=min(max_neighbours + 1, count), distance_upper_bound=radius_m)
    distance, index = distance[:, 1:], index[:, 1:]  # drop the point itself
    valid = np.isfinite(distance)
    source = np.repeat(np.arange(count), index.shape[1])[valid.ravel()]
    target = index[valid]
    bins = _angle_bins(normals, points, source, target)
    spfh = np.zeros((count, 3 * FPFH_BINS))
    for angle in range(3):
        spfh.ravel()[:] += np.bincount(source * (3 * FPFH_BINS) + angle * FPFH_BINS + bins[:, angle], minlength=spfh.size)
    spfh /= np.maximum(spfh[:, :FPFH_BINS].sum(axis=1, keepdims=True), 1.0)
    weights = csr_matrix((1.0 / np.maximum(distance[valid], 1e-3), (source, target)), shape=(count, count))  # 1 mm floor
    neighbour_count = np.maximum(valid.sum(axis=1, keepdims=True), 1)
    features = spfh + (weights @ spfh) / neighbour_count
    for angle in range(3):
        block = features[:, angle * FPFH_BINS:(angle + 1) * FPFH_BINS]
        block /= np.maximum(block.sum(axis=1, keepdims=True), 1e-12)
    return features.astype(np.float32)
