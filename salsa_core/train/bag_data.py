"""Training sequences from ROS 2 bags: with a reference trajectory, or with odometry as weak labels.

Weak labels (fine-tuning on the user's own data without reference poses): every cloud is
registered with KISS-ICP; positives are frames close in odometry AND close in time (drift is
small there), negatives are frames far in odometry but still within a time window, and a
query without a positive is paired with an augmented view of itself
(:func:`weak_label_triplets` sets those rules).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from salsa_core.config.odometry import OdometryConfig
from salsa_core.config.train import TripletConfig
from salsa_core.io.rosbag import read_pointclouds
from salsa_core.io.trajectory import pose_arrays, read_tum
from salsa_core.odometry import KissOdometry, OdometryError
from salsa_core.train.datasets import ArraySequence, DatasetError, interpolate_poses
from salsa_core.types import PointCloud

logger = logging.getLogger(__name__)


def reference_bag_sequence(
    bag: str | Path,
    reference: str | Path,
    topic: str = "/points",
    name: str | None = None,
    place: str | None = None,
    max_points: int | None = None,
) -> ArraySequence:
    """Clouds of a bag with poses interpolated from a TUM reference trajectory.

    Args:
        bag: bag folder or file.
        reference: TUM file of ``T_world_sensor`` (the clouds' frame) over the bag's time.
        topic: PointCloud2 topic.
        name: sequence name; default the bag's name.
        place: default the sequence name.
        max_points: per-cloud cap passed to the bag reader.

    Clouds stamped outside the reference time range are dropped with a warning. The clouds are
    held in memory (float32).

    Raises:
        DatasetError: no cloud lies within the reference time range.
    """
    name = name or Path(bag).stem
    clouds = list(read_pointclouds(bag, topic, max_points=max_points))
    trajectory = pose_arrays(read_tum(reference))
    reference_stamps = trajectory.stamps
    stamps = np.array([c.stamp for c in clouds])
    inside = (stamps >= reference_stamps.min()) & (stamps <= reference_stamps.max())
    if not inside.any():
        raise DatasetError(f"no cloud of {bag} on {topic} lies within the time range of {reference}; is it the right trajectory?")
    if not inside.all():
        logger.warning("%s: %d clouds outside the reference time range dropped", name, int((~inside).sum()))
    order = np.argsort(reference_stamps)
    T = interpolate_poses(reference_stamps[order], trajectory.poses[order], stamps[inside])
    kept = [c for c, keep in zip(clouds, inside) if keep]
    return ArraySequence.from_pointclouds(name, place or name, kept, T)


def odometry_sequence(clouds: Iterable[PointCloud], odometry: OdometryConfig, name: str, place: str | None = None) -> ArraySequence:
    """Register clouds with KISS-ICP; the odometry poses become the (weak) labels.

    Each frame keeps the deskewed, range-cropped points at the pose time, its stamp is
    ``cloud.stamp + time_offset_s``. Clouds the odometry refuses are skipped with a warning.

    Raises:
        DatasetError: fewer than 2 clouds could be registered.
    """
    tracker = KissOdometry(odometry)
    points, poses, stamps = [], [], []
    for index, cloud in enumerate(clouds):
        try:
            result = tracker.register(cloud.points, cloud.times)
        except OdometryError as error:
            logger.warning("%s: cloud %d skipped by the odometry: %s", name, index, error)
            continue
        points.append(result.points.astype(np.float32))
        poses.append(result.T_odom_sensor)
        stamps.append(cloud.stamp + result.time_offset_s)
    if len(points) < 2:
        raise DatasetError(f"{name}: only {len(points)} clouds could be registered; weak labels need a drive")
    return ArraySequence(name, place or name, points, np.stack(poses), np.array(stamps))


def weak_label_bag_sequence(
    bag: str | Path, odometry: OdometryConfig, topic: str = "/points", name: str | None = None, max_points: int | None = None
) -> ArraySequence:
    """:func:`odometry_sequence` over the clouds of a bag (streamed, one cloud in memory at a time)."""
    name = name or Path(bag).stem
    return odometry_sequence(read_pointclouds(bag, topic, max_points=max_points), odometry, name)


def weak_label_triplets(triplets: TripletConfig, positive_window_s: float, negative_window_s: float) -> TripletConfig:
    """``triplets`` with the weak-label rules: positives within ``positive_window_s`` and
    negatives within ``negative_window_s`` of the query in its own sequence (s), and augmented
    self-views for queries without a positive."""
    rules = {"max_positive_time_gap_s": positive_window_s, "max_negative_time_gap_s": negative_window_s, "self_positive": True}
    return TripletConfig.model_validate({**triplets.model_dump(), **rules})
