"""Hand-crafted FPFH local features: shape, normalisation, rotation invariance, distinctiveness."""

import numpy as np
from test_verification_scenes import box_scene, observe, planar_pose

from salsa_core.geometry import make_transform, transform_points, voxel_downsample, yaw_matrix
from salsa_core.verification.fpfh import FPFH_BINS, fpfh_features
from salsa_core.verification.matching import mutual_nearest_neighbours, normalize_features


def _cloud():
    rng = np.random.default_rng(0)
    return voxel_downsample(observe(box_scene(rng), planar_pose(0.0, 0.0, 0.0), rng, count=20000, max_range_m=25.0), 0.5)


def test_features_are_three_normalised_histograms():
    features = fpfh_features(_cloud())
    assert features.shape[1] == 3 * FPFH_BINS and features.dtype == np.float32
    sums = features.reshape(len(features), 3, FPFH_BINS).sum(axis=2)
    np.testing.assert_allclose(sums[sums.sum(axis=1) > 0], 1.0, atol=1e-5)
    assert fpfh_features(np.zeros((2, 3))).shape == (2, 3 * FPFH_BINS)


def test_features_are_invariant_to_rotation_about_the_sensor():
    cloud = _cloud()
    rotated = transform_points(make_transform(yaw_matrix(2.1)), cloud)
    np.testing.assert_allclose(fpfh_features(rotated), fpfh_features(cloud), atol=1e-4)


def test_mutual_matches_of_a_rescan_are_mostly_the_same_places():
    rng = np.random.default_rng(1)
    world = box_scene(rng)
    T_world_query = planar_pose(1.0, 0.5, 0.8)
    match = voxel_downsample(observe(world, np.eye(4), rng, count=30000, max_range_m=25.0), 0.5)
    query = voxel_downsample(observe(world, T_world_query, rng, count=30000, max_range_m=25.0), 0.5)
    pairs = mutual_nearest_neighbours(normalize_features(fpfh_features(query)), normalize_features(fpfh_features(match)))
    moved = transform_points(T_world_query, query[pairs.source])
    gap = np.linalg.norm(moved - match[pairs.target], axis=1)
    chance = np.linalg.norm(moved - match[rng.permutation(pairs.target)], axis=1)  # same pairs, shuffled
    assert np.mean(gap < 1.0) > 10 * max(np.mean(chance < 1.0), 1e-3)
