"""Typed data passed between the stages of the loop-closure pipeline.

Conventions used everywhere in salsa_core:
- A pose ``T_a_b`` is a (4, 4) float64 homogeneous matrix that maps points expressed in frame b
  into frame a: ``p_a = T_a_b @ p_b``.
- Frames follow REP-105: ``map`` -> ``odom`` -> ``sensor``. Odometry gives ``T_odom_sensor``; the
  pose graph gives ``T_map_sensor`` per keyframe and the correction ``T_map_odom``.
- Points are (N, 3) arrays in metres in the sensor frame unless stated otherwise.
- Stamps are float seconds (ROS time as ``sec + nanosec * 1e-9``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class PointCloud:
    """One LiDAR sweep, ROS-free.

    Attributes:
        points: (N, 3) float64 x, y, z in metres, sensor frame; only finite points.
        stamp: header stamp of the sweep in seconds.
        frame_id: the sensor frame name (``header.frame_id``).
        times: (N,) float64 per-point time in seconds relative to the earliest point of the
            sweep (so ``times.min() == 0``), or None when the cloud carries no time field.
        intensity: (N,) float32 intensity / reflectivity, or None when absent.
    """

    points: np.ndarray
    stamp: float
    frame_id: str = "sensor"
    times: np.ndarray | None = None
    intensity: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.points.shape[0])


@dataclass(frozen=True)
class DescriptorMatch:
    """How well two place descriptors agree.

    Attributes:
        distance: descriptor distance, smaller is more similar (unit depends on the descriptor:
            L2 for SALSA, cosine distance in [0, 1] for Scan Context).
        yaw_rad: estimated yaw of the query relative to the match (rotation about the sensor z
            axis, radians, ``T_match_query`` yaw) when the descriptor provides one, else None.
    """

    distance: float
    yaw_rad: float | None = None


@runtime_checkable
class PlaceDescriptor(Protocol):
    """What the database needs of any place descriptor (Scan Context, SALSA, ...)."""

    @property
    def retrieval_key(self) -> np.ndarray:
        """(D,) float32 vector searched by nearest neighbour (L2) to pre-select candidates."""

    @property
    def query_keys(self) -> np.ndarray:
        """(V, D) float32 keys tried when this descriptor is a query (row 0 is ``retrieval_key``;
        more rows for descriptors that describe a scan from several views); an entry's
        pre-selection distance is the smallest over the rows."""

    def for_storage(self) -> PlaceDescriptor:
        """The descriptor as a database entry keeps it (without query-only data)."""

    def compare(self, other: PlaceDescriptor) -> DescriptorMatch:
        """Full distance between this (query) descriptor and ``other`` (a database entry)."""


@dataclass
class Keyframe:
    """A scan kept for place recognition and the pose graph.

    Attributes:
        id: keyframe index, 0-based, increasing in time and unique across sessions (a loaded session's ids are kept; new keyframes continue after its largest).
        stamp: seconds.
        T_odom_sensor: (4, 4) float64 odometry pose of the sensor at ``stamp``.
        points: (M, 3) float32 deskewed points subsampled for verification, sensor frame, metres.
        descriptor: the place descriptor of this keyframe (None until computed).
        session: index of the mapping session the keyframe belongs to (0 for the live one,
            loaded maps get other indices).
    """

    id: int
    stamp: float
    T_odom_sensor: np.ndarray
    points: np.ndarray
    descriptor: PlaceDescriptor | None = None
    session: int = 0


@dataclass(frozen=True)
class LoopCandidate:
    """A database entry retrieved for a query keyframe.

    Attributes:
        query_id: id of the query keyframe.
        match_id: id of the retrieved keyframe.
        rank: 0-based rank in the retrieval list.
        match: descriptor distance and optional yaw estimate.
    """

    query_id: int
    match_id: int
    rank: int
    match: DescriptorMatch


@dataclass(frozen=True)
class GateFailure:
    """Why a verification gate rejected a candidate.

    Attributes:
        gate: the config field name of the gate that failed (e.g. ``"min_inlier_ratio"``).
        value: the measured value.
        threshold: the configured threshold it was compared with (same unit as ``value``).
    """

    gate: str
    value: float
    threshold: float

    def __str__(self) -> str:
        return f"{self.gate}: {self.value:.4g} vs {self.threshold:.4g}"


@dataclass(frozen=True)
class LoopDecision:
    """The verifier's verdict on one candidate.

    Attributes:
        candidate: the retrieval candidate that was verified.
        accepted: True when every gate passed.
        T_match_query: (4, 4) float64 relative pose mapping query-sensor points into the match
            sensor frame, or None when no pose was estimated.
        scores: named measurements (e.g. ``sgv_score``, ``inliers``, ``inlier_ratio``,
            ``rmse_m``, ``overlap``); every number the gates looked at.
        failure: the first gate that failed, or None when accepted.
    """

    candidate: LoopCandidate
    accepted: bool
    T_match_query: np.ndarray | None = None
    scores: dict[str, float] = field(default_factory=dict)
    failure: GateFailure | None = None

    @property
    def reason(self) -> str:
        """'accepted' or a human-readable rejection reason."""
        return "accepted" if self.accepted else str(self.failure)


@dataclass(frozen=True)
class ScanResult:
    """What the pipeline reports after each scan.

    Attributes:
        stamp: seconds.
        T_odom_sensor: (4, 4) odometry pose of the sensor.
        T_map_odom: (4, 4) latest map->odom correction from the pose graph.
        T_map_sensor: (4, 4) corrected pose, ``T_map_odom @ T_odom_sensor``.
        keyframe_id: id of the keyframe made from this scan, or None.
        loops: every candidate verified while processing this scan, accepted or not.
    """

    stamp: float
    T_odom_sensor: np.ndarray
    T_map_odom: np.ndarray
    T_map_sensor: np.ndarray
    keyframe_id: int | None = None
    loops: tuple[LoopDecision, ...] = ()

    @property
    def is_keyframe(self) -> bool:
        return self.keyframe_id is not None

    @property
    def accepted_loops(self) -> tuple[LoopDecision, ...]:
        return tuple(d for d in self.loops if d.accepted)
