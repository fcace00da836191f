"""Synthetic scenes and keyframes shared by the verification tests, and checks of their frames.

A scene is a set of world points on a ground plane and boxes. ``observe`` expresses the scene in a
sensor frame ``T_world_sensor`` (independent sampling and noise per observation), so two
observations of the same place differ like two real scans. ``keypoint_pairs`` builds SALSA-like
keypoints and features where a chosen fraction of the query's features are true copies.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from salsa_core.descriptor.salsa_descriptor import SalsaDescriptor
from salsa_core.geometry import invert_transform, make_transform, transform_points, yaw_matrix
from salsa_core.types import DescriptorMatch, Keyframe, LoopCandidate
from salsa_core.verification.matching import mutual_nearest_neighbours, nearest_neighbours, normalize_features

GROUND_Z_M = -1.7
FEATURE_DIM = 16


def box_scene(rng: np.random.Generator, extent_m: float = 40.0, boxes: int = 25) -> np.ndarray:
    """(N, 3) float64 world points: a ground plane and ``boxes`` random boxes (sides and tops)."""
    ground = rng.uniform(-extent_m, extent_m, size=(20000, 2))
    parts = [np.c_[ground, np.full(len(ground), GROUND_Z_M)]]
    for _ in range(boxes):
        centre = rng.uniform(-0.9 * extent_m, 0.9 * extent_m, size=2)
        size = np.r_[rng.uniform(1.0, 6.0, size=2), rng.uniform(1.0, 8.0)]
        count = int(100 * size.sum()) + 400
        local = rng.uniform(-0.5, 0.5, size=(count, 3)) * size
        face = rng.integers(0, 5, size=count)  # 0..2: +x +y top, 3..4: -x -y
        axis = face % 3
        sign = np.where(face < 3, 1.0, -1.0)
        local[np.arange(count), axis] = np.where(axis == 2, 0.5 * size[2], sign * 0.5 * size[axis])
        local[:, 2] += GROUND_Z_M + 0.5 * size[2]
        local[:, :2] += centre
        parts.append(local)
    return np.vstack(parts)


def observe(world: np.ndarray, T_world_sensor: np.ndarray, rng: np.random.Generator, count: int = 15000,
            max_range_m: float = 40.0, noise_m: float = 0.02) -> np.ndarray:
    """(count, 3) float32 points of ``world`` seen from ``T_world_sensor``, in the sensor frame."""
    local = transform_points(invert_transform(T_world_sensor), world)
    local = local[np.linalg.norm(local[:, :2], axis=1) < max_range_m]
    keep = rng.choice(len(local), size=min(count, len(local)), replace=False)
    return (local[keep] + rng.normal(0.0, noise_m, size=(len(keep), 3))).astype(np.float32)


def planar_pose(x_m: float, y_m: float, yaw_rad: float) -> np.ndarray:
    """(4, 4) T_world_sensor at (x, y) with heading yaw_rad."""
    return make_transform(yaw_matrix(yaw_rad), [x_m, y_m, 0.0])


@dataclass(frozen=True)
class DescriptorPair:
    query: SalsaDescriptor
    match: SalsaDescriptor


def keypoint_pairs(match_points: np.ndarray, T_match_query: np.ndarray, rng: np.random.Generator, count: int = 1500,
                   outlier_fraction: float = 0.5, noise_m: float = 0.03, feature_noise: float = 0.05, outliers: str = "random"):
    """SALSA-like descriptors of a query and its match with a known fraction of true features.

    The match's keypoints are ``count`` of its points with random unit features. The query's
    keypoints are the same places seen from the query (moved by inv(T_match_query), plus noise);
    a ``1 - outlier_fraction`` share carry a noisy copy of the match feature. The rest carry
    ``outliers="random"`` features (their nearest neighbour is some unrelated keypoint, and
    mutual matching drops most of them), or ``outliers="swapped"``: a noisy copy of another
    outlier's match feature, so that they still pair mutually with a wrong keypoint and the
    mutual correspondences hold the same ``outlier_fraction`` of outliers.

    Returns:
        DescriptorPair of the query's and the match's SalsaDescriptor.
    """
    pick = rng.choice(len(match_points), size=count, replace=False)
    match_keypoints = match_points[pick].astype(np.float32)
    match_features = rng.normal(size=(count, FEATURE_DIM)).astype(np.float32)
    query_keypoints = transform_points(invert_transform(T_match_query), match_keypoints) + rng.normal(0.0, noise_m, size=(count, 3))
    query_features = match_features + feature_noise * rng.normal(size=(count, FEATURE_DIM)).astype(np.float32)
    wrong = np.flatnonzero(rng.random(count) < outlier_fraction)
    if outliers == "random":
        query_features[wrong] = rng.normal(size=(len(wrong), FEATURE_DIM))
    elif outliers == "swapped":
        wrong = rng.permutation(wrong)
        query_features[wrong] = query_features[np.roll(wrong, 1)]  # a cycle: each outlier takes another's feature
    else:
        raise ValueError(f"outliers must be 'random' or 'swapped', got {outliers!r}")
    order = rng.permutation(count)  # no meaning in the order of the query's keypoints
    query = SalsaDescriptor(np.zeros(256, np.float32), query_keypoints[order].astype(np.float32), query_features[order].astype(np.float32))
    match = SalsaDescriptor(np.zeros(256, np.float32), match_keypoints, match_features)
    return DescriptorPair(query, match)


def keyframe(id_: int, points: np.ndarray, descriptor=None, T_odom_sensor: np.ndarray | None = None) -> Keyframe:
    return Keyframe(id=id_, stamp=float(id_), T_odom_sensor=np.eye(4) if T_odom_sensor is None else T_odom_sensor,
                    points=points, descriptor=descriptor)


def candidate(query_id: int, match_id: int, rank: int = 0, yaw_rad: float | None = None) -> LoopCandidate:
    return LoopCandidate(query_id=query_id, match_id=match_id, rank=rank, match=DescriptorMatch(0.1, yaw_rad))


def test_observe_expresses_world_points_in_the_sensor_frame():
    rng = np.random.default_rng(0)
    world = np.array([[10.0, 0.0, 0.0]])
    T_world_sensor = planar_pose(10.0, -5.0, np.pi / 2)  # sensor at (10, -5) looking along +y
    seen = observe(world, T_world_sensor, rng, noise_m=0.0)
    np.testing.assert_allclose(seen, [[5.0, 0.0, 0.0]], atol=1e-5)  # 5 m straight ahead


def test_keypoint_pairs_true_features_mark_the_same_place():
    rng = np.random.default_rng(1)
    match_points = box_scene(rng)
    T_match_query = planar_pose(3.0, 1.0, 0.7)
    pair = keypoint_pairs(match_points, T_match_query, rng, count=400, outlier_fraction=0.0, noise_m=0.0)
    query, match = pair.query, pair.match
    nearest = nearest_neighbours(normalize_features(query.local_features), normalize_features(match.local_features))
    moved = transform_points(T_match_query, query.keypoints)
    np.testing.assert_allclose(moved, match.keypoints[nearest], atol=1e-4)


def test_swapped_outliers_survive_mutual_matching_as_wrong_pairs():
    rng = np.random.default_rng(2)
    T_match_query = planar_pose(3.0, 1.0, 0.7)
    pair = keypoint_pairs(box_scene(rng), T_match_query, rng, count=1000, outlier_fraction=0.6, outliers="swapped")
    pairs = mutual_nearest_neighbours(normalize_features(pair.query.local_features), normalize_features(pair.match.local_features))
    moved = transform_points(T_match_query, pair.query.keypoints[pairs.source])
    true_pair = np.linalg.norm(moved - pair.match.keypoints[pairs.target], axis=1) < 0.5
    assert len(pairs) > 950
    assert 0.35 < true_pair.mean() < 0.45
