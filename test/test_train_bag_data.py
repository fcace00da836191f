"""Weak labels from KISS-ICP odometry, and their triplet rules."""

import numpy as np
import pytest

from salsa_core.config.odometry import OdometryConfig
from salsa_core.config.train import TripletConfig
from salsa_core.train.bag_data import odometry_sequence, weak_label_triplets
from salsa_core.train.datasets import DatasetError, TrainingSet
from salsa_core.train.toy import toy_sequence
from salsa_core.train.triplets import build_triplet_index
from salsa_core.types import PointCloud


def _clouds(count=40):
    drive = toy_sequence(0, scans=100)  # outbound leg: ~1 m between scans
    return drive, [PointCloud(points=drive.load(i).astype(np.float64), stamp=float(drive.stamps[i])) for i in range(count)]


def test_odometry_poses_follow_the_drive():
    drive, clouds = _clouds()
    weak = odometry_sequence(clouds, OdometryConfig(voxel_size_m=0.5, max_num_threads=1), "mine")
    assert len(weak) == 40 and weak.place == "mine"
    truth = np.linalg.inv(drive.poses[0]) @ drive.poses[:40]
    assert np.abs(weak.poses[:, :3, 3] - truth[:, :3, 3]).max() < 0.2
    np.testing.assert_allclose(weak.stamps, drive.stamps[:40])


def test_weak_label_rules_limit_positives_and_negatives_in_time():
    drive, clouds = _clouds()
    weak = odometry_sequence(clouds, OdometryConfig(voxel_size_m=0.5, max_num_threads=1), "mine")
    rules = weak_label_triplets(TripletConfig(positive_radius_m=2.5, negative_radius_m=5.0), positive_window_s=30.0, negative_window_s=100.0)
    index = build_triplet_index(TrainingSet([weak]), rules)
    stamps = weak.stamps
    for query in range(len(weak)):
        assert np.all(np.abs(stamps[index.positives[query]] - stamps[query]) <= 30.0)
    mask = index.negative_mask(np.array([0]), np.arange(len(weak)))[0]
    assert mask.any() and np.all(np.abs(stamps[mask] - stamps[0]) <= 100.0)
    assert index.queries.size == len(weak)  # self-views for any query without a positive


def test_too_few_registered_clouds_is_an_error():
    with pytest.raises(DatasetError, match="weak labels need a drive"):
        odometry_sequence([PointCloud(points=np.zeros((0, 3)), stamp=0.0)], OdometryConfig(), "empty")
