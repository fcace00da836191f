"""Augmentation keeps track of its rigid part; correspondences follow the relative pose."""

import numpy as np

from salsa_core.config.train import AugmentConfig, TrainPreprocessConfig
from salsa_core.geometry import invert_transform, make_transform, transform_points, yaw_matrix
from salsa_core.train.augmentation import augment_cloud, sector_mask
from salsa_core.train.batches import build_triplet_batch, prepare_cloud
from salsa_core.train.correspondences import voxel_correspondences
from salsa_core.train.datasets import ArraySequence, TrainingSet
from salsa_core.train.mining import Triplet


def _ring(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    angle = rng.uniform(0, 2 * np.pi, n)
    radius = rng.uniform(5, 30, n)
    return np.stack([radius * np.cos(angle), radius * np.sin(angle), rng.uniform(-1.0, 3.0, n)], axis=1)


def test_rigid_part_maps_original_points_onto_augmented_ones():
    points = _ring()
    config = AugmentConfig(max_dropout=0.0, occlusion_probability=0.0, noise_sigma_m=0.0, max_height_jitter_m=0.5)
    out = augment_cloud(points, config, np.random.default_rng(3))
    assert out.points.shape == points.shape and out.points.dtype == np.float32
    np.testing.assert_allclose(out.points, transform_points(out.T_augmented_sensor, points), atol=1e-4)
    assert not np.allclose(out.T_augmented_sensor, np.eye(4))


def test_dropout_and_occlusion_remove_points():
    points = _ring(5000)
    config = AugmentConfig(max_dropout=0.5, occlusion_probability=1.0, max_occlusion_deg=90.0, max_yaw_deg=0.0, noise_sigma_m=0.0, max_height_jitter_m=0.0)
    out = augment_cloud(points, config, np.random.default_rng(1))
    assert len(out.points) < len(points)


def test_sector_mask_wraps_around():
    points = np.array([[1.0, 0.01, 0.0], [1.0, -0.01, 0.0], [-1.0, 0.0, 0.0]])
    assert sector_mask(points, start_deg=350.0, width_deg=20.0).tolist() == [True, True, False]


def test_disabled_augmentation_is_identity():
    points = _ring(100)
    out = augment_cloud(points, AugmentConfig(enabled=False), np.random.default_rng(0))
    np.testing.assert_array_equal(out.points, points.astype(np.float32))
    np.testing.assert_array_equal(out.T_augmented_sensor, np.eye(4))


def test_correspondences_recover_a_known_shift():
    xyz_a = np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [0.0, 5.0, 0.0]])
    T_a_b = make_transform(yaw_matrix(0.3), [1.0, 2.0, 0.0])
    xyz_b = transform_points(invert_transform(T_a_b), xyz_a[[2, 0]])
    xyz_b = np.vstack([xyz_b, [[100.0, 100.0, 0.0]]])
    pairs = voxel_correspondences(xyz_a, xyz_b, T_a_b, radius_m=0.1)
    assert pairs.tolist() == [[2, 0], [0, 1]]


def test_triplet_batch_correspondences_survive_augmentation():
    world = _ring(3000, seed=5)
    T_w_q = make_transform(yaw_matrix(0.0), [0.0, 0.0, 0.0])
    T_w_p = make_transform(yaw_matrix(0.5), [1.5, 0.0, 0.0])
    T_w_n = make_transform(translation=[200.0, 0.0, 0.0])
    clouds = [transform_points(invert_transform(T), world) for T in (T_w_q, T_w_p, T_w_n)]
    sequence = ArraySequence("s", "w", clouds, np.stack([T_w_q, T_w_p, T_w_n]), np.arange(3.0))
    preprocess = TrainPreprocessConfig(ground_height_m=None)
    augment = AugmentConfig(max_dropout=0.0, occlusion_probability=0.0, noise_sigma_m=0.0)
    batch = build_triplet_batch(TrainingSet([sequence]), [Triplet(0, 1, 2)], preprocess, augment, 0.05, np.random.default_rng(0))
    assert batch.voxels.num_clouds == 3
    voxels = len(prepare_cloud(clouds[0], preprocess))
    # both clouds see the same points; most voxels keep the same representative point
    assert batch.pairs[0].shape[0] > 0.5 * voxels


def test_zero_points_stay_invalid_after_augmentation():
    """No-return rows (0, 0, 0), which voxelize removes, must not become a point at the sensor:
    noise and the height change would move them off zero, past voxelize's zero-point filter."""
    points = np.vstack([_ring(1000), np.zeros((200, 3))])
    config = AugmentConfig(max_dropout=0.0, occlusion_probability=0.0, noise_sigma_m=0.02, max_height_jitter_m=0.2)
    out = augment_cloud(points, config, np.random.default_rng(0))
    assert len(out.points) == 1000  # the 1000 ring points, none of the 200 zero rows
    np.testing.assert_allclose(out.points, transform_points(out.T_augmented_sensor, points[:1000]), atol=0.2)
    sensor = transform_points(out.T_augmented_sensor, np.zeros((1, 3)))
    voxels = prepare_cloud(out.points, TrainPreprocessConfig()).points.numpy()
    assert np.linalg.norm(voxels - sensor, axis=1).min() > 4.0  # the ring starts 5 m out
