"""SpectralGV: re-rank loop candidates by the spectral consistency of feature correspondences.

For each candidate, every (subsampled) query keypoint is paired with its nearest neighbour in the
candidate's local-feature space. Two pairs (p_i, q_i), (p_j, q_j) are compatible when a rigid
motion could map one onto the other: M_ij = max(0, 1 - (||p_i - p_j|| - ||q_i - q_j||)^2 / d^2).
The leading eigenvector v of M (power iteration from ones) weights the consistent cluster and
the score is v^T M v / N. A true revisit has a large consistent cluster; a distractor does not.

Bounded cost: the query is subsampled uniformly to N = ``num_points`` keypoints and each candidate
to ``candidate_points``; the query's (N, N) distances are computed once for all candidates, and
compatibility matrices are built ``batch_size`` candidates at a time in a reused float32 buffer,
so memory is (batch_size + 1) * N^2 * 4 bytes (8 MB for the defaults N = 1000, batch_size = 1).
One candidate per block was measured fastest on 2 CPU cores: its 4 MB matrix stays in L2.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from salsa_core.config.verification import SpectralGVConfig
from salsa_core.verification.matching import nearest_neighbours, normalize_features
from salsa_core.verification.sampling import uniform_subsample

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class SpectralGVResult:
    """SpectralGV scores of B candidates for one query.

    Attributes:
        scores: (B,) float64 v^T M v / N per candidate (0 for a candidate without keypoints).
        num_correspondences: N, correspondences per candidate (query keypoints used).
    """

    scores: np.ndarray
    num_correspondences: int

    def ranking(self) -> np.ndarray:
        """(B,) int64 candidate indices by descending score (stable for ties)."""
        return np.argsort(-self.scores, kind="stable").astype(np.int64)


def _scaled_distances(points: torch.Tensor, scale: float, out: torch.Tensor | None = None) -> torch.Tensor:
    """(B, N, N) pairwise distances / scale of (B, N, 3) points via one batched matrix product.

    Points are centred first so that the Gram expansion keeps float32 precision.
    """
    points = points - points.mean(dim=1, keepdim=True)
    squared = (points * points).sum(dim=2, keepdim=True)
    ones = torch.ones_like(squared)
    inv = 1.0 / (scale * scale)
    left = torch.cat([points * inv, squared * inv, ones * inv], dim=2)  # (B, N, 5)
    right = torch.cat([-2.0 * points, ones, squared], dim=2)  # (B, N, 5)
    out = torch.bmm(left, right.transpose(1, 2), out=out)
    return out.clamp_(min=0.0).sqrt_()


class SpectralGV:
    """Scores candidates for one query; deterministic for a given ``config.seed``."""

    def __init__(self, config: SpectralGVConfig | None = None):
        self.config = config or SpectralGVConfig()

    def score(
        self,
        query_keypoints: np.ndarray,
        query_features: np.ndarray,
        candidate_keypoints: Sequence[np.ndarray],
        candidate_features: Sequence[np.ndarray],
    ) -> SpectralGVResult:
        """SpectralGV score of each candidate.

        Args:
            query_keypoints: (Mq, 3) float keypoints, query sensor frame, metres.
            query_features: (Mq, D) float local features (L2-normalised here).
            candidate_keypoints: B arrays (Mc, 3), each in its own sensor frame.
            candidate_features: B arrays (Mc, D).

        Returns:
            SpectralGVResult with B scores.
        """
        if len(candidate_keypoints) != len(candidate_features):
            raise ValueError(f"{len(candidate_keypoints)} candidate keypoint sets but {len(candidate_features)} feature sets")
        config = self.config
        rng = np.random.default_rng(config.seed)
        count = len(candidate_keypoints)
        scores = np.zeros(count)
        keep = uniform_subsample(len(query_keypoints), config.num_points, rng)
        n = int(keep.shape[0])
        if n == 0:
            return SpectralGVResult(scores, 0)
        query_points = torch.from_numpy(np.asarray(query_keypoints, dtype=np.float32)[keep])
        features = normalize_features(query_features[keep])
        query_distances = _scaled_distances(query_points[None], config.distance_m)[0]  # (N, N)

        matched = []  # (index, (N, 3) matched candidate keypoints)
        for index, (points, candidate) in enumerate(zip(candidate_keypoints, candidate_features)):
            if len(points) == 0:
                continue
            subset = uniform_subsample(len(points), config.candidate_points, rng)
            nearest = nearest_neighbours(features, normalize_features(candidate[subset]))
            matched.append((index, np.asarray(points, dtype=np.float32)[subset][nearest]))

        buffer = torch.empty(min(config.batch_size, max(len(matched), 1)), n, n)
        for start in range(0, len(matched), config.batch_size):
            block = matched[start:start + config.batch_size]
            compatibility = buffer[: len(block)]
            _scaled_distances(torch.from_numpy(np.stack([points for _, points in block])), config.distance_m, out=compatibility)
            compatibility.sub_(query_distances).square_().neg_().add_(1.0).clamp_(min=0.0)
            vector = torch.ones(len(block), n, 1)
            for _ in range(config.power_iterations):
                vector = torch.bmm(compatibility, vector)
                vector = vector / vector.norm(dim=1, keepdim=True).clamp_(min=1e-12)
            block_scores = (vector * torch.bmm(compatibility, vector)).sum(dim=(1, 2)) / n
            for (index, _), value in zip(block, block_scores.tolist()):
                scores[index] = value
        return SpectralGVResult(scores, n)
