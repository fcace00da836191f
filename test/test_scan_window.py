"""Merging consecutive scans into the newest scan's frame: the geometry, the pipeline's window of
recent scans, and the evaluation's merged sequence."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from salsa_core.geometry import invert_transform
from salsa_core.scan_window import RecentScans, merge_into_frame
from salsa_core.train.datasets import ArraySequence, DatasetError, MergedScanSequence


def _pose(yaw_deg: float, x: float, y: float, z: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    T[:3, 3] = [x, y, z]
    return T


def _seen_from(T_world_sensor: np.ndarray, points_world: np.ndarray) -> np.ndarray:
    T = invert_transform(T_world_sensor)
    return points_world @ T[:3, :3].T + T[:3, 3]


@pytest.fixture()
def world_points():
    return np.random.default_rng(0).uniform(-20.0, 20.0, size=(50, 3))


POSES = [_pose(0.0, 0.0, 0.0), _pose(10.0, 1.5, 0.2, 0.1), _pose(25.0, 3.0, 0.9, -0.05)]


def test_merged_points_land_where_the_newest_sensor_sees_them(world_points):
    clouds = [_seen_from(T, world_points[k::3]) for k, T in enumerate(POSES)]
    merged = merge_into_frame(POSES[-1], clouds, POSES)
    expected = _seen_from(POSES[-1], np.concatenate([world_points[k::3] for k in range(3)]))
    assert merged.shape == (50, 3) and merged.dtype == np.float64
    np.testing.assert_allclose(merged, expected, atol=1e-9)


def test_merge_checks_its_inputs(world_points):
    with pytest.raises(ValueError, match="one pose per cloud"):
        merge_into_frame(POSES[0], [world_points], POSES)
    with pytest.raises(ValueError, match=r"cloud 0 must have shape \(M, 3\)"):
        merge_into_frame(POSES[0], [world_points[:, :2]], POSES[:1])
    with pytest.raises(ValueError, match="pose of cloud 0"):
        merge_into_frame(POSES[0], [world_points], [np.full((4, 4), 2.0)])


def test_recent_scans_keep_the_newest_few(world_points):
    window = RecentScans(2)
    with pytest.raises(ValueError, match="add"):
        window.merged()
    clouds = [_seen_from(T, world_points[k::3]) for k, T in enumerate(POSES)]
    for T, cloud in zip(POSES, clouds):
        window.add(T, cloud)
    assert len(window) == 2
    np.testing.assert_allclose(window.merged(), _seen_from(POSES[2], np.concatenate([world_points[1::3], world_points[2::3]])), atol=1e-9)
    with pytest.raises(ValueError, match=">= 1"):
        RecentScans(0)


def test_a_window_of_one_hands_the_scan_back_untouched(world_points):
    window = RecentScans(1)
    window.add(POSES[0], world_points)
    window.add(POSES[1], world_points[:7])
    merged = window.merged()
    assert merged.shape == (7, 3) and np.shares_memory(merged, world_points)


def test_merged_sequence_takes_every_step_th_scan_with_the_ones_before_it(world_points):
    poses = np.stack([_pose(5.0 * i, 0.8 * i, 0.1 * i) for i in range(7)])
    clouds = [_seen_from(T, world_points[i::7]) for i, T in enumerate(poses)]
    base = ArraySequence("drive", "town", clouds, poses, np.arange(7) * 0.1)
    merged = MergedScanSequence(base, scans=3, step=3)
    assert len(merged) == 3 and merged.name == "drive_merged3" and merged.place == "town"
    np.testing.assert_allclose(merged.stamps, [0.0, 0.3, 0.6])
    np.testing.assert_allclose(merged.poses, poses[[0, 3, 6]])
    first = merged.load(0)
    assert first.dtype == np.float32 and len(first) == len(clouds[0])  # nothing before the first scan
    np.testing.assert_allclose(merged.load(2), _seen_from(poses[6], np.concatenate([world_points[i::7] for i in (4, 5, 6)])), atol=1e-4)
    assert MergedScanSequence(base, scans=1).name == "drive"
    with pytest.raises(DatasetError, match=">= 1"):
        MergedScanSequence(base, scans=0)
