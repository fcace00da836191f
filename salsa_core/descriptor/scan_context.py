"""Scan Context (G. Kim & A. Kim, IROS 2018): the baseline place descriptor.

A scan is binned on a polar grid in the sensor's x-y plane (rings by horizontal range, sectors
by azimuth) and each bin keeps the highest point above the ground. Two scans are compared by the
mean cosine distance of their sector columns, minimised over circular column shifts; the best
shift is the yaw between the scans. The ring key (mean of each ring) is rotation invariant and
pre-selects candidates by nearest neighbour; the sector key (mean of each sector) gives a coarse
shift that the full comparison refines in a small window around it.

Sign convention of the yaw: ``compare`` returns the yaw of ``T_match_query``, i.e. the rotation
about the sensor z axis that, applied to the query points, aligns them with the match points
(``p_match ~ Rz(yaw) @ p_query``). Column ``j`` of a matrix covers azimuths
``[j, j + 1) * 2 pi / num_sectors`` measured counter-clockwise from the sensor x axis, so a
query rotated by ``+yaw`` has its columns shifted by ``+yaw / sector_width``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from salsa_core.config.scan_context import ScanContextConfig
from salsa_core.types import DescriptorMatch, PlaceDescriptor

logger = logging.getLogger(__name__)


def _unit_columns(matrix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Columns of ``matrix`` (R, S) scaled to unit L2 norm (empty columns stay zero), in float64:
    float32 norms leave cosines of a column with itself up to 1 + 1e-7, distances below 0.

    Returns:
        (R, S) float64 unit columns and (S,) bool mask of the non-empty columns.
    """
    matrix = np.asarray(matrix, dtype=np.float64)
    norms = np.linalg.norm(matrix, axis=0)
    occupied = norms > 0.0
    unit = np.zeros(matrix.shape, dtype=np.float64)
    unit[:, occupied] = matrix[:, occupied] / norms[occupied]
    return unit, occupied


@dataclass(frozen=True)
class ScanContextDescriptor:
    """The Scan Context of one scan.

    Attributes:
        matrix: (num_rings, num_sectors) float32, per bin the maximum point height above the
            ground (``z + sensor_height_m``, metres); 0 where a bin holds no point. Ring ``i``
            covers horizontal ranges ``[i, i + 1) * max_range_m / num_rings``; sector ``j``
            covers azimuths ``[j, j + 1) * 2 pi / num_sectors`` counter-clockwise from +x.
        ring_key: (num_rings,) float32 mean height of each ring; rotation invariant; the
            retrieval key.
        sector_key: (num_sectors,) float32 mean height of each sector; used for the coarse
            shift alignment in ``compare``.
        search_ratio: fraction of the sectors searched around the coarse shift (0, 1].
    """

    matrix: np.ndarray
    ring_key: np.ndarray
    sector_key: np.ndarray
    search_ratio: float = 0.1

    def __post_init__(self) -> None:
        """Refuse what ``compare`` would turn into a silent wrong distance or a numpy error.

        Raises:
            ValueError: ``matrix`` has a non-finite bin (a NaN column would count as empty and
                the descriptor would still match), or ``search_ratio`` is outside (0, 1].
        """
        if not np.all(np.isfinite(self.matrix)):
            raise ValueError("Scan Context matrix has NaN or infinite bins; rebuild the descriptor from finite points")
        if not 0.0 < self.search_ratio <= 1.0:
            raise ValueError(f"Scan Context search_ratio must lie in (0, 1], got {self.search_ratio}; use the config's scan_context.search_ratio")

    @classmethod
    def from_matrix(cls, matrix: np.ndarray, search_ratio: float = 0.1) -> ScanContextDescriptor:
        """The descriptor of a (num_rings, num_sectors) height matrix (keys derived from it)."""
        matrix = np.ascontiguousarray(matrix, dtype=np.float32)
        if matrix.ndim != 2:
            raise ValueError(f"a Scan Context matrix must be 2-D (num_rings, num_sectors), got shape {matrix.shape}")
        return cls(
            matrix=matrix,
            ring_key=matrix.mean(axis=1, dtype=np.float64).astype(np.float32),
            sector_key=matrix.mean(axis=0, dtype=np.float64).astype(np.float32),
            search_ratio=float(search_ratio),
        )

    @property
    def num_sectors(self) -> int:
        return int(self.matrix.shape[1])

    @property
    def sector_width_rad(self) -> float:
        return 2.0 * np.pi / self.num_sectors

    @property
    def retrieval_key(self) -> np.ndarray:
        """(num_rings,) float32 ring key."""
        return self.ring_key

    @property
    def query_keys(self) -> np.ndarray:
        """(1, num_rings) float32: the ring key alone (it is already invariant to yaw)."""
        return self.ring_key[None, :]

    def for_storage(self) -> ScanContextDescriptor:
        return self

    def _candidate_shifts(self, other: ScanContextDescriptor) -> np.ndarray:
        """Column shifts of this (query) matrix to try, nearest to the sector-key alignment first.

        Returns:
            (K,) int64 shifts in [0, num_sectors), no duplicates.
        """
        sectors = self.num_sectors
        shifts = np.arange(sectors)
        # rolled[s, j] = query sector_key[j - s]: the query key shifted by s columns.
        rolled = self.sector_key[(np.arange(sectors)[None, :] - shifts[:, None]) % sectors]
        coarse = int(np.argmin(np.linalg.norm(rolled - other.sector_key[None, :], axis=1)))
        radius = int(round(0.5 * self.search_ratio * sectors))
        offsets = sorted(range(-radius, radius + 1), key=abs)
        return np.asarray(list(dict.fromkeys((coarse + o) % sectors for o in offsets)), dtype=np.int64)

    def compare(self, other: PlaceDescriptor) -> DescriptorMatch:
        """Column-shift cosine distance between this (query) descriptor and ``other`` (a match).

        The distance is, minimised over the searched column shifts ``s`` of the query matrix, the
        mean of ``1 - cos`` over the column pairs where both columns are non-empty (1.0 when no
        pair is). It lies in [0, 1] for non-negative heights (0 for identical scans) and at most
        2 otherwise.

        Returns:
            DescriptorMatch with the distance and ``yaw_rad`` of ``T_match_query`` in
            (-pi, pi], a multiple of the sector width (see the module docstring for the sign).

        Raises:
            TypeError: ``other`` is not a ScanContextDescriptor.
            ValueError: the two matrices have different shapes (different configs).
        """
        if not isinstance(other, ScanContextDescriptor):
            raise TypeError(f"a ScanContextDescriptor can only be compared with another, not {type(other).__name__}")
        if other.matrix.shape != self.matrix.shape:
            raise ValueError(
                f"Scan Context shapes differ ({self.matrix.shape} vs {other.matrix.shape}); "
                "both descriptors must come from the same num_rings / num_sectors"
            )
        sectors = self.num_sectors
        query_unit, query_occupied = _unit_columns(self.matrix)
        match_unit, match_occupied = _unit_columns(other.matrix)
        cosines = query_unit.T @ match_unit  # (S, S): cos(query column a, match column b)
        shifts = self._candidate_shifts(other)  # (K,)
        columns = np.arange(sectors)
        query_columns = (columns[None, :] - shifts[:, None]) % sectors  # (K, S)
        pair_cos = np.clip(cosines[query_columns, columns[None, :]], -1.0, 1.0)  # (K, S); rounding stays within [-1, 1]
        valid = query_occupied[query_columns] & match_occupied[None, :]  # (K, S)
        counts = valid.sum(axis=1)
        sums = np.where(valid, pair_cos, 0.0).sum(axis=1)
        distances = np.where(counts > 0, 1.0 - sums / np.maximum(counts, 1), 1.0)
        best = int(np.argmin(distances))
        yaw = float(shifts[best]) * self.sector_width_rad
        yaw = float(np.pi - (np.pi - yaw) % (2.0 * np.pi))  # wrap to (-pi, pi]
        return DescriptorMatch(distance=float(distances[best]), yaw_rad=yaw)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The descriptor as named arrays, for the database file (inverse of ``from_arrays``)."""
        return {
            "matrix": self.matrix,
            "ring_key": self.ring_key,
            "sector_key": self.sector_key,
            "search_ratio": np.asarray(self.search_ratio, dtype=np.float64),
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> ScanContextDescriptor:
        """Rebuild a descriptor from ``to_arrays`` output; raises ValueError when inconsistent."""
        matrix = np.ascontiguousarray(arrays["matrix"], dtype=np.float32)
        ring_key = np.ascontiguousarray(arrays["ring_key"], dtype=np.float32)
        sector_key = np.ascontiguousarray(arrays["sector_key"], dtype=np.float32)
        if matrix.ndim != 2 or ring_key.shape != (matrix.shape[0],) or sector_key.shape != (matrix.shape[1],):
            raise ValueError(
                f"inconsistent Scan Context arrays: matrix {matrix.shape}, ring_key {ring_key.shape}, "
                f"sector_key {sector_key.shape}"
            )
        return cls(matrix=matrix, ring_key=ring_key, sector_key=sector_key, search_ratio=float(arrays["search_ratio"]))


class ScanContextExtractor:
    """Computes Scan Context descriptors with one configuration."""

    def __init__(self, config: ScanContextConfig | None = None):
        self.config = config or ScanContextConfig()

    def compute(self, points: np.ndarray) -> ScanContextDescriptor:
        """The Scan Context of one scan.

        Args:
            points: (N, 3) or (N, 3 + C) array (any float dtype) of x, y, z in metres, sensor
                frame (z up); extra columns such as intensity are ignored, non-finite points and
                points beyond ``max_range_m`` horizontally are skipped.

        Returns:
            ScanContextDescriptor of shape (num_rings, num_sectors).

        Raises:
            ValueError: ``points`` is not a 2-D array with at least 3 columns.
        """
        points = np.asarray(points)
        if points.ndim != 2 or points.shape[1] < 3:
            raise ValueError(f"points must be an (N, 3) array of x, y, z, got shape {points.shape}")
        cfg = self.config
        xyz = points[:, :3].astype(np.float32, copy=False)
        x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        ranges = np.hypot(x, y)
        keep = np.isfinite(ranges) & np.isfinite(z) & (ranges <= cfg.max_range_m)
        x, y, z, ranges = x[keep], y[keep], z[keep], ranges[keep]

        rings = np.minimum((ranges * (cfg.num_rings / cfg.max_range_m)).astype(np.int64), cfg.num_rings - 1)
        azimuth = np.mod(np.arctan2(y, x), 2.0 * np.pi)  # [0, 2 pi]
        sectors = np.minimum((azimuth * (cfg.num_sectors / (2.0 * np.pi))).astype(np.int64), cfg.num_sectors - 1)

        heights = np.full(cfg.num_rings * cfg.num_sectors, -np.inf, dtype=np.float32)
        np.maximum.at(heights, rings * cfg.num_sectors + sectors, z + np.float32(cfg.sensor_height_m))
        heights[np.isneginf(heights)] = 0.0
        if not keep.any():
            logger.warning("no point within %.1f m: the Scan Context is empty", cfg.max_range_m)
        return ScanContextDescriptor.from_matrix(heights.reshape(cfg.num_rings, cfg.num_sectors), cfg.search_ratio)
