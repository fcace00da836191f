"""SE(3) and voxel-grid helpers."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from salsa_core.geometry import (
    as_transform,
    invert_transform,
    make_transform,
    mounting_pose,
    planar_pose,
    rotation_angle,
    transform_points,
    voxel_downsample,
    voxel_downsample_indices,
    yaw_angle,
    yaw_matrix,
)


@pytest.fixture
def random_transform() -> np.ndarray:
    rng = np.random.default_rng(0)
    return make_transform(Rotation.random(random_state=1).as_matrix(), rng.normal(size=3) * 10)


def test_make_transform_places_blocks():
    R = yaw_matrix(0.3)
    T = make_transform(R, [1.0, 2.0, 3.0])
    assert T.dtype == np.float64 and T.shape == (4, 4)
    np.testing.assert_array_equal(T[:3, :3], R)
    np.testing.assert_array_equal(T[:3, 3], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
    np.testing.assert_array_equal(make_transform(), np.eye(4))
    with pytest.raises(ValueError, match="3 elements"):
        make_transform(translation=[1.0, 2.0])
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        make_transform(np.eye(4))


def test_invert_transform(random_transform):
    np.testing.assert_allclose(invert_transform(random_transform) @ random_transform, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(invert_transform(random_transform), np.linalg.inv(random_transform), atol=1e-12)


def test_invert_transform_inverts_each_of_a_stack():
    rng = np.random.default_rng(4)
    stack = np.stack([make_transform(Rotation.random(random_state=k).as_matrix(), rng.normal(size=3) * 10) for k in range(12)]).reshape(3, 4, 4, 4)
    inverses = invert_transform(stack)
    assert inverses.shape == (3, 4, 4, 4)
    np.testing.assert_allclose(inverses, np.linalg.inv(stack), atol=1e-12)
    with pytest.raises(ValueError, match=r"\(\.\.\., 4, 4\)"):
        invert_transform(np.eye(3))


def test_transform_points_matches_homogeneous_product(random_transform):
    points = np.random.default_rng(2).normal(size=(50, 3))
    homogeneous = np.c_[points, np.ones(50)] @ random_transform.T
    np.testing.assert_allclose(transform_points(random_transform, points), homogeneous[:, :3], atol=1e-12)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        transform_points(random_transform, np.zeros(3))


def test_yaw_matrix_and_yaw_angle():
    R = yaw_matrix(np.pi / 2)
    np.testing.assert_allclose(R @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)  # counter-clockwise
    for yaw in (-3.0, -0.5, 0.0, 1.2, 3.1):
        assert yaw_angle(make_transform(yaw_matrix(yaw), [5, 6, 7])) == pytest.approx(yaw)
    assert yaw_angle(yaw_matrix(2 * np.pi + 0.25)) == pytest.approx(0.25)


def test_rotation_angle():
    assert rotation_angle(np.eye(4)) == 0.0
    assert rotation_angle(yaw_matrix(0.7)) == pytest.approx(0.7)
    assert rotation_angle(yaw_matrix(-0.7)) == pytest.approx(0.7)
    axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    assert rotation_angle(Rotation.from_rotvec(axis * 2.5).as_matrix()) == pytest.approx(2.5)
    assert rotation_angle(Rotation.from_rotvec(axis * np.pi).as_matrix()) == pytest.approx(np.pi)
    assert rotation_angle(yaw_matrix(1e-9)) == pytest.approx(0.0, abs=1e-7)


def test_as_transform_accepts_valid_and_names_the_problem(random_transform):
    out = as_transform(random_transform.tolist(), "T_a_b")
    assert out.dtype == np.float64
    np.testing.assert_array_equal(out, random_transform)
    bad_row = random_transform.copy()
    bad_row[3, 0] = 1.0
    scaled = random_transform.copy()
    scaled[:3, :3] *= 1.1
    mirrored = random_transform.copy()
    mirrored[:3, 0] *= -1
    non_finite = random_transform.copy()
    non_finite[0, 3] = np.nan
    for bad, message in [(np.eye(3), "shape"), (bad_row, "last row"), (scaled, "proper rotation"),
                         (mirrored, "proper rotation"), (non_finite, "non-finite")]:
        with pytest.raises(ValueError, match=message) as info:
            as_transform(bad, "T_a_b")
        assert "T_a_b" in str(info.value)


def test_voxel_downsample_keeps_first_point_per_voxel():
    points = np.array([
        [0.1, 0.1, 0.1],  # voxel (0, 0, 0)
        [0.9, 0.2, 0.3],  # voxel (0, 0, 0) again: dropped
        [1.1, 0.1, 0.1],  # voxel (1, 0, 0)
        [-0.1, 0.1, 0.1],  # voxel (-1, 0, 0)
        [1.5, 0.5, 0.5],  # voxel (1, 0, 0) again: dropped
        [0.1, 0.1, -0.5],  # voxel (0, 0, -1)
    ])
    np.testing.assert_array_equal(voxel_downsample_indices(points, 1.0), [0, 2, 3, 5])
    np.testing.assert_array_equal(voxel_downsample(points, 1.0), points[[0, 2, 3, 5]])
    np.testing.assert_array_equal(voxel_downsample_indices(points, 10.0), [0, 3, 5])  # floor, not truncation
    assert voxel_downsample(points.astype(np.float32), 1.0).dtype == np.float32


def test_voxel_downsample_one_point_per_occupied_voxel():
    points = np.random.default_rng(3).uniform(-20, 20, (20000, 3))
    kept = voxel_downsample(points, 2.0)
    keys = np.floor(kept / 2.0)
    assert len(np.unique(keys, axis=0)) == len(kept)  # no voxel twice
    assert len(np.unique(np.floor(points / 2.0), axis=0)) == len(kept)  # every occupied voxel once


def test_voxel_downsample_edge_cases():
    assert voxel_downsample(np.zeros((0, 3)), 0.5).shape == (0, 3)
    with pytest.raises(ValueError, match="voxel_size_m"):
        voxel_downsample(np.zeros((3, 3)), 0.0)
    with pytest.raises(ValueError, match="non-finite"):
        voxel_downsample(np.array([[np.nan, 0.0, 0.0]]), 0.5)
    with pytest.raises(ValueError, match="larger voxel size"):
        voxel_downsample(np.array([[1e6, 0.0, 0.0]]), 0.1)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        voxel_downsample(np.zeros((4, 2)), 0.5)


def test_planar_pose_reads_x_y_z_and_yaw_in_degrees_and_refuses_anything_else():
    T = planar_pose("12.5, -3, 0.5, 90")
    np.testing.assert_allclose(T[:3, 3], [12.5, -3.0, 0.5])
    assert yaw_angle(T) == pytest.approx(np.pi / 2)
    for text in ("1,2,90", "1,2,3,4,5", "a,b,c,d", "1,2,3,nan", ""):
        with pytest.raises(ValueError, match="4 comma-separated numbers"):
            planar_pose(text)


def test_mounting_pose_reads_urdf_roll_pitch_yaw_in_degrees():
    T = mounting_pose("0.2,0,1.8,0,0,90")
    np.testing.assert_allclose(T[:3, 3], [0.2, 0.0, 1.8])
    np.testing.assert_allclose(T[:3, :3], yaw_matrix(np.pi / 2), atol=1e-12)
    tilted = mounting_pose("0,0,0,10,20,30")  # fixed axes: R = Rz(30) Ry(20) Rx(10)
    c, s = np.cos, np.sin
    rx = np.array([[1, 0, 0], [0, c(np.radians(10)), -s(np.radians(10))], [0, s(np.radians(10)), c(np.radians(10))]])
    ry = np.array([[c(np.radians(20)), 0, s(np.radians(20))], [0, 1, 0], [-s(np.radians(20)), 0, c(np.radians(20))]])
    np.testing.assert_allclose(tilted[:3, :3], yaw_matrix(np.radians(30)) @ ry @ rx, atol=1e-12)
    with pytest.raises(ValueError, match="6 comma-separated numbers x,y,z,roll_deg"):
        mounting_pose("0,0,0,90")
