"""Admit or skip incoming PointCloud2 messages before they reach the pipeline.

Every reason a scan is skipped has a name (``SkipReason``) so the node can count it in its
diagnostics and warn about it (throttled) instead of failing.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Any

from salsa_core.io.pointcloud2 import PointCloudError, decode_pointcloud2
from salsa_core.types import PointCloud


class SkipReason(str, Enum):
    """Why a scan did not produce odometry."""

    MALFORMED = "malformed"
    EMPTY = "empty"
    STAMP_NOT_INCREASING = "stamp_not_increasing"
    FRAME_ID_CHANGED = "frame_id_changed"
    ODOMETRY_FAILED = "odometry_failed"
    INTERNAL_ERROR = "internal_error"


@dataclass(frozen=True)
class Skipped:
    """A scan that was not processed.

    Attributes:
        reason: the counter it goes to.
        detail: a sentence for the log saying what was wrong and what to do.
    """

    reason: SkipReason
    detail: str


@dataclass(frozen=True)
class Admitted:
    """A scan that passed the gate.

    Attributes:
        cloud: the decoded cloud (finite points only, sensor frame, metres).
        clipped_from: the message's point count when it was subsampled to ``max_points``, else None.
    """

    cloud: PointCloud
    clipped_from: int | None = None


class InputGate:
    """Decode a PointCloud2 and check it against the stream so far.

    A scan is skipped when it cannot be decoded (missing x/y/z, data length that does not match
    the layout), has no finite point, is not newer than the last admitted scan, or comes in
    another frame than the first admitted scan. Clouds above ``max_points`` are subsampled.
    """

    def __init__(self, max_points: int):
        """
        Args:
            max_points: points kept per cloud at most (uniform subsample above it).
        """
        self.max_points = max_points
        self._last_stamp: float | None = None
        self._frame_id: str | None = None

    @property
    def frame_id(self) -> str | None:
        """The frame of the first admitted scan (None before it)."""
        return self._frame_id

    def reset(self) -> None:
        """Forget the last stamp and the frame (after a pipeline reset)."""
        self._last_stamp = None
        self._frame_id = None

    def admit(self, msg: Any) -> Admitted | Skipped:
        """Decode ``msg`` (a sensor_msgs/PointCloud2 or look-alike) and check it."""
        try:
            cloud = decode_pointcloud2(msg, max_points=self.max_points)
        except PointCloudError as error:
            return Skipped(SkipReason.MALFORMED, f"malformed PointCloud2: {error}")
        if len(cloud) == 0:
            return Skipped(SkipReason.EMPTY, f"cloud at {cloud.stamp:.3f} s has no finite point; check the driver")
        if self._last_stamp is not None and cloud.stamp <= self._last_stamp:
            return Skipped(
                SkipReason.STAMP_NOT_INCREASING,
                f"cloud stamp {cloud.stamp:.6f} s is not after the previous {self._last_stamp:.6f} s; "
                "call ~/reset if the source restarted (e.g. a bag played again)",
            )
        if self._frame_id is not None and cloud.frame_id != self._frame_id:
            return Skipped(
                SkipReason.FRAME_ID_CHANGED,
                f"cloud frame_id {cloud.frame_id!r} differs from {self._frame_id!r} of the first cloud; "
                "publish one sensor per node, or call ~/reset to switch sensors",
            )
        self._last_stamp = cloud.stamp
        self._frame_id = cloud.frame_id
        total = int(msg.height) * int(msg.width)
        clipped = total if len(cloud) == self.max_points and total > self.max_points else None
        return Admitted(cloud, clipped)
