"""SALSA preprocessing: filters, one point per voxel, order independence, voxel cap."""

import numpy as np
import pytest
import torch

from salsa_core.descriptor.preprocess import voxelize


def _scan(n: int = 5000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform([-20.0, -20.0, -2.5], [20.0, 20.0, 3.0], size=(n, 3)).astype(np.float32)


def test_zero_non_finite_and_ground_points_are_removed():
    points = np.array(
        [[0.0, 0.0, 0.0], [np.nan, 1.0, 1.0], [np.inf, 0.0, 0.0], [3.0, 0.0, -1.6], [3.0, 0.0, -1.2], [5.0, 5.0, 1.0]],
        dtype=np.float32,
    )
    cloud = voxelize(points, voxel_size_m=0.5, ground_height_m=-1.5)
    assert sorted(map(tuple, cloud.points.tolist())) == [(3.0, 0.0, pytest.approx(-1.2)), (5.0, 5.0, 1.0)]
    assert len(voxelize(points, voxel_size_m=0.5, ground_height_m=None)) == 3


def test_one_point_per_voxel_the_one_closest_to_the_voxel_centre():
    points = np.array([[1.15, 0.0, 0.0], [0.95, 0.1, 0.0], [1.2, 0.2, 0.2], [3.0, 3.0, 3.0]], dtype=np.float32)
    cloud = voxelize(points, voxel_size_m=0.5, ground_height_m=None)
    assert len(cloud) == 2
    np.testing.assert_allclose(cloud.points.numpy(), [[0.95, 0.1, 0.0], [3.0, 3.0, 3.0]], rtol=1e-6)
    assert cloud.coords.tolist() == [[0, 0, 0], [4, 6, 6]]  # round(p / 0.5) shifted to start at 0
    assert cloud.points.dtype == torch.float32 and cloud.coords.dtype == torch.int64


def test_result_does_not_depend_on_the_input_order():
    points = _scan()
    points = np.concatenate([points, points[:500]])  # exact duplicates too
    reference = voxelize(points)
    for seed in range(3):
        shuffled = voxelize(points[np.random.default_rng(seed).permutation(len(points))])
        assert torch.equal(shuffled.points, reference.points)
        assert torch.equal(shuffled.coords, reference.coords)


def test_voxel_cap_is_a_reproducible_uniform_subset():
    points = _scan(20000)
    full = voxelize(points)
    capped = voxelize(points, max_voxels=1000, seed=4)
    assert len(full) > 1000 and len(capped) == 1000
    assert torch.equal(capped.points, voxelize(points, max_voxels=1000, seed=4).points)
    assert not torch.equal(capped.points, voxelize(points, max_voxels=1000, seed=5).points)
    full_rows = {tuple(p) for p in full.points.tolist()}
    assert all(tuple(p) in full_rows for p in capped.points.tolist())
    assert capped.coords.min(dim=0).values.tolist() == [0, 0, 0]


def test_empty_and_tiny_inputs():
    assert len(voxelize(np.zeros((0, 3), dtype=np.float32))) == 0
    assert len(voxelize(np.zeros((10, 3), dtype=np.float32))) == 0  # only zero points
    one = voxelize(np.array([[1.0, 2.0, 0.0, 0.7]], dtype=np.float64))  # intensity column ignored
    assert one.points.tolist() == [[1.0, 2.0, 0.0]] and one.coords.tolist() == [[0, 0, 0]]
    with pytest.raises(ValueError, match="x, y, z"):
        voxelize(np.zeros((4, 2)))
