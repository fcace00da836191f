"""Visualisation markers, ROS-free: line segments drawn as one visualization_msgs LINE_LIST."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LineMarker:
    """K line segments ``points_a[i] -> points_b[i]`` drawn as one LINE_LIST marker.

    Attributes:
        ns: marker namespace.
        id: marker id within the namespace.
        points_a: (K, 3) float64 segment starts, metres, in ``frame_id``.
        points_b: (K, 3) float64 segment ends, metres, in ``frame_id``.
        rgba: colour (red, green, blue, alpha), each in [0, 1].
        frame_id: the frame the points are expressed in.
        width_m: line width (m).
    """

    ns: str
    id: int
    points_a: np.ndarray
    points_b: np.ndarray
    rgba: tuple[float, float, float, float] = (0.0, 1.0, 0.0, 1.0)
    frame_id: str = "map"
    width_m: float = 0.1

    def __post_init__(self) -> None:
        a, b = np.asarray(self.points_a), np.asarray(self.points_b)
        if a.ndim != 2 or a.shape[1:] != (3,) or a.shape != b.shape:
            raise ValueError(f"points_a {a.shape} and points_b {b.shape} must both be (K, 3) arrays of segment ends")
        if len(self.rgba) != 4 or not all(0.0 <= float(c) <= 1.0 for c in self.rgba):
            raise ValueError(f"rgba {self.rgba} must be four numbers in [0, 1]")
        if not self.width_m > 0.0:
            raise ValueError(f"width_m must be > 0 m, got {self.width_m}")

    @property
    def segment_points(self) -> np.ndarray:
        """(2K, 3) float64 ends interleaved a0, b0, a1, b1, ... (LINE_LIST order)."""
        points = np.empty((2 * len(self.points_a), 3), dtype=np.float64)
        points[0::2] = self.points_a
        points[1::2] = self.points_b
        return points
