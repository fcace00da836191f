"""InputGate: every bad input the node must survive is skipped with its reason, or clipped."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from salsa_core.io.pointcloud2 import cloud_message_from_array
from salsa_core.types import PointCloud
from salsa_ros.input_gate import Admitted, InputGate, Skipped, SkipReason
from salsa_ros.messages import cloud_msg


def _cloud(stamp: float = 1.0, frame_id: str = "lidar", n: int = 500, seed: int = 0) -> PointCloud:
    points = np.random.default_rng(seed).uniform(-20.0, 20.0, (n, 3))
    return PointCloud(points=points, stamp=stamp, frame_id=frame_id, times=np.linspace(0.0, 0.1, n))


def _xyz_array(n: int, value: float = 1.0, names=("x", "y", "z")) -> np.ndarray:
    array = np.zeros(n, dtype=[(name, "<f4") for name in names])
    for name in names:
        array[name] = value
    return array


def test_good_clouds_are_admitted_in_order_as_rclpy_messages():
    gate = InputGate(max_points=10_000)
    for k in range(3):
        outcome = gate.admit(cloud_msg(_cloud(stamp=1.0 + 0.1 * k)))
        assert isinstance(outcome, Admitted) and outcome.clipped_from is None
        assert outcome.cloud.points.shape == (500, 3) and outcome.cloud.frame_id == "lidar"
    assert gate.frame_id == "lidar"


@pytest.mark.parametrize(
    "message, reason",
    [
        (cloud_message_from_array(_xyz_array(0), 1.0, "lidar"), SkipReason.EMPTY),
        (cloud_message_from_array(_xyz_array(100, np.nan), 1.0, "lidar"), SkipReason.EMPTY),
        (cloud_message_from_array(_xyz_array(100, names=("x", "y", "intensity")), 1.0, "lidar"), SkipReason.MALFORMED),
    ],
    ids=["empty", "all_nan", "missing_z"],
)
def test_unusable_clouds_are_skipped(message, reason):
    outcome = InputGate(max_points=10_000).admit(message)
    assert isinstance(outcome, Skipped) and outcome.reason is reason and outcome.detail


def test_truncated_data_is_malformed():
    message = cloud_message_from_array(_xyz_array(100), 1.0, "lidar")
    truncated = dataclasses.replace(message, data=message.data[:-5])
    outcome = InputGate(max_points=10_000).admit(truncated)
    assert isinstance(outcome, Skipped) and outcome.reason is SkipReason.MALFORMED
    assert "bytes" in outcome.detail


def test_stamps_must_increase_and_frame_must_not_change_until_reset():
    gate = InputGate(max_points=10_000)
    assert isinstance(gate.admit(cloud_msg(_cloud(stamp=2.0))), Admitted)
    for stamp in (2.0, 1.5):
        outcome = gate.admit(cloud_msg(_cloud(stamp=stamp)))
        assert isinstance(outcome, Skipped) and outcome.reason is SkipReason.STAMP_NOT_INCREASING
    outcome = gate.admit(cloud_msg(_cloud(stamp=3.0, frame_id="other")))
    assert isinstance(outcome, Skipped) and outcome.reason is SkipReason.FRAME_ID_CHANGED
    assert isinstance(gate.admit(cloud_msg(_cloud(stamp=3.1))), Admitted)
    gate.reset()
    assert isinstance(gate.admit(cloud_msg(_cloud(stamp=0.5, frame_id="other"))), Admitted)


def test_huge_cloud_is_clipped_to_max_points():
    gate = InputGate(max_points=1000)
    outcome = gate.admit(cloud_msg(_cloud(n=5000)))
    assert isinstance(outcome, Admitted)
    assert len(outcome.cloud) == 1000 and outcome.clipped_from == 5000
