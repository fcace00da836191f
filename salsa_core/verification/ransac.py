"""6-DoF pose from putative correspondences: vectorised 3-point RANSAC with Kabsch.

Each batch draws ``batch_size`` triples at once, prunes them by edge-length ratio, fits all
survivors with one batched SVD, rejects those whose own three points do not align within the
inlier distance, and scores the rest against every correspondence with one matrix product.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from salsa_core.config.verification import RansacConfig
from salsa_core.verification.kabsch import kabsch_transform

logger = logging.getLogger(__name__)

_EDGES = ((0, 1), (1, 2), (0, 2))  # the three edges of a sampled triple


@dataclass(frozen=True)
class RansacResult:
    """Outcome of RANSAC on K putative correspondences.

    Attributes:
        T_target_source: (4, 4) float64 pose mapping source points into the target frame, fitted
            on the inliers of the best hypothesis; None when no hypothesis survived pruning.
        inliers: (K,) bool, correspondences within the inlier distance under that pose.
        num_correspondences: K.
        iterations: hypotheses drawn (pruned ones included).
    """

    T_target_source: np.ndarray | None
    inliers: np.ndarray
    num_correspondences: int
    iterations: int

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())

    @property
    def inlier_ratio(self) -> float:
        """num_inliers / K (0 when K = 0)."""
        return self.num_inliers / self.num_correspondences if self.num_correspondences else 0.0


def required_iterations(inlier_ratio: float, confidence: float, sample_size: int = 3) -> float:
    """Hypotheses needed to draw one all-inlier sample with probability ``confidence``."""
    good_sample = inlier_ratio**sample_size
    if good_sample <= 0.0:
        return math.inf
    if good_sample >= 1.0:
        return 1.0
    return math.log(1.0 - confidence) / math.log(1.0 - good_sample)


def _squared_residuals(T: np.ndarray, source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(H, K) squared distances (m^2) ||R_h s_k + t_h - t_k||^2 for (H, 4, 4) poses, (K, 3) points."""
    offset = T[:, :3, :3] @ source.T + (T[:, :3, 3:] - target.T[None])  # (H, 3, K)
    return np.einsum("hik,hik->hk", offset, offset)


def _plausible_triples(source: np.ndarray, target: np.ndarray, triples: np.ndarray, edge_ratio: float) -> np.ndarray:
    """(B,) bool: every edge of the triple has min/max length ratio >= edge_ratio in both clouds."""
    keep = np.ones(triples.shape[0], dtype=bool)
    for a, b in _EDGES:
        source_length = np.linalg.norm(source[triples[:, a]] - source[triples[:, b]], axis=1)
        target_length = np.linalg.norm(target[triples[:, a]] - target[triples[:, b]], axis=1)
        longer = np.maximum(source_length, target_length)
        shorter = np.minimum(source_length, target_length)
        keep &= (longer > 0.0) & (shorter >= edge_ratio * longer)
    return keep


def ransac_pose(source: np.ndarray, target: np.ndarray, config: RansacConfig) -> RansacResult:
    """Estimate ``T_target_source`` from corresponding points with outliers.

    Args:
        source: (K, 3) float source points (e.g. query keypoints, query sensor frame, metres).
        target: (K, 3) float corresponding target points (e.g. match keypoints, match frame).
        config: edge-ratio pruning, inlier distance, confidence, iteration cap, batch size,
            refits and seed. The result is deterministic for a given seed.

    Returns:
        RansacResult; ``T_target_source`` is None when K < 3 or no triple survived pruning.
        Cost: about iterations * K * 9 multiply-adds for scoring, in batches of batch_size.
    """
    source = np.asarray(source, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    if source.shape != target.shape or source.ndim != 2 or source.shape[1] != 3:
        raise ValueError(f"source and target must both have shape (K, 3), got {source.shape} and {target.shape}")
    count = source.shape[0]
    if count < 3:
        return RansacResult(None, np.zeros(count, dtype=bool), count, 0)
    rng = np.random.default_rng(config.seed)
    limit = config.inlier_distance_m**2
    best_T, best_inliers = None, -1
    needed = float(config.max_iterations)
    drawn = 0
    while drawn < min(needed, config.max_iterations):
        batch = int(min(config.batch_size, config.max_iterations - drawn))
        drawn += batch
        triples = rng.integers(0, count, size=(batch, 3))
        triples = triples[_plausible_triples(source, target, triples, config.edge_ratio)]
        if triples.shape[0] == 0:
            continue
        T = kabsch_transform(source[triples], target[triples])  # (H, 4, 4)
        sample_aligned = np.einsum("hij,hkj->hki", T[:, :3, :3], source[triples]) + T[:, None, :3, 3]
        consistent = np.linalg.norm(sample_aligned - target[triples], axis=2).max(axis=1) <= config.inlier_distance_m
        T = T[consistent]
        if T.shape[0] == 0:
            continue
        counts = (_squared_residuals(T, source, target) <= limit).sum(axis=1)
        best = int(np.argmax(counts))
        if counts[best] > best_inliers:
            best_T, best_inliers = T[best], int(counts[best])
            needed = required_iterations(best_inliers / count, config.confidence)
    if best_T is None:
        logger.debug("RANSAC: no triple of %d correspondences survived pruning in %d draws", count, drawn)
        return RansacResult(None, np.zeros(count, dtype=bool), count, drawn)
    inliers = _squared_residuals(best_T[None], source, target)[0] <= limit
    for _ in range(config.refit_iterations):
        if inliers.sum() < 3:
            break
        refit = kabsch_transform(source[inliers], target[inliers])
        refit_inliers = _squared_residuals(refit[None], source, target)[0] <= limit
        if refit_inliers.sum() < inliers.sum():
            break
        unchanged = np.array_equal(refit_inliers, inliers)
        best_T, inliers = refit, refit_inliers
        if unchanged:
            break
    return RansacResult(best_T, inliers, count, drawn)
