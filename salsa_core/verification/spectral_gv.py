"""SpectralGV: re-rank loop candidates by the spectral consistency of feature correspondences.

For each candidate, every (subsampled) query keypoint is paired with its nearest neighbour in the
candidate's local-feature space. Two pairs (p_i, q_i), (p_j, q_j) are compatible when a rigid
motion could map one onto the other: M_ij = max(0, 1 - (||p_i - p_j|| - ||q_i - q_j||)^2 / d^2).
The leading eigenvector v of M (power iteration from ones) weights the consistent cluster and
the score is v^T M v / N. A true revisit has a large consistent cluster; a distractor does not.

Overlap (a departure from upstream): a look-alike elsewhere can agree on a few repeated
structures and score high, yet its scan, moved by the rigid motion of that cluster (Kabsch on the
correspondences that carry it), does not lie on the query's. Each candidate's ranking score is
its score times that overlap: the share of its keypoints (a uniform ``overlap_points`` of them)
within ``overlap_radius_m`` of a query keypoint once moved (``overlap_radius_m: null`` ranks by
the score alone).

Ranking (a departure from upstream, which orders by score alone): several scans of one place
score alike, and the score does not say which lies nearest. So the correspondences that carry
the cluster (weight >= ``pose_weight_ratio`` x the largest) fit a rigid motion (Kabsch), whose
translation is the distance between the two sensors; the candidates whose ranking score is at
least ``nearest_score_ratio`` x the best, and lying (by the map) within ``nearest_max_offset_m``
of the top-ranked one, come first, nearest first, then the rest by ranking score.

Bounded cost: the query is subsampled uniformly (seeded, whatever the input order) to
N = ``num_points`` keypoints and each candidate to ``candidate_points``; the query's (N, N)
distances are computed once for all candidates, and the candidates' compatibility matrices are
built ``batch_size`` at a time, as one (B, N, N) float32 batch. Peak memory is therefore
(batch_size + 1) * N^2 * 4 bytes plus 1 MiB of blocks: 2 MB for the defaults (N = 500,
batch_size = 1), 21 MB for all top-20 candidates at once (batch_size = 20), whatever the
keypoint counts. Each batch is built in row blocks of about 1 MiB that stay in cache, and the
first power iteration (M 1 = the row sums) is taken from those blocks while they are there.
One candidate per batch was measured fastest on 2 CPU cores (its matrix stays in cache).
N = 500 costs a quarter of N = 1000's compatibility work and re-ranks almost as well with the
first-stage weights shipped then (SALSA + SGV Recall@1 at 5 m, measured 2026-12-15: held-out world 101, vlp16,
159 queries, 91.2% against 92.5%; real Livox hku2, 31 queries, 77.4% for both).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from salsa_core.config.verification import SpectralGVConfig
from salsa_core.verification.kabsch import kabsch_transform, spans_a_plane
from salsa_core.verification.matching import nearest_neighbours, normalize_features
from salsa_core.verification.sampling import uniform_subsample


@dataclass(frozen=True)
class SpectralGVResult:
    """SpectralGV scores of B candidates for one query.

    Attributes:
        scores: (B,) float64 v^T M v / N per candidate (0 for a candidate without keypoints).
        motions: (B, 4, 4) float64 ``T_query_candidate`` per candidate: the rigid motion (Kabsch)
            of the correspondences that carry its consistent cluster, mapping candidate-sensor
            points into the query's sensor frame; all NaN when fewer than 3 carry it or they lie on one line.
        overlaps: (B,) float64 share in [0, 1] of the candidate's keypoints (``overlap_points`` of them) within
            ``SpectralGVConfig.overlap_radius_m`` of a query keypoint once moved by that motion
            (0 without one); all 1 when the overlap is not computed.
        num_correspondences: N, correspondences per candidate (query keypoints used).
        nearest_score_ratio: candidates whose ranking score is at least this fraction of the best
            are ranked nearest first (``SpectralGVConfig.nearest_score_ratio``).
        nearest_max_offset_m: ...and only those within this of the top-ranked candidate on the
            map (m; ``SpectralGVConfig.nearest_max_offset_m``); None = no check.
    """

    scores: np.ndarray
    motions: np.ndarray
    overlaps: np.ndarray
    num_correspondences: int
    nearest_score_ratio: float
    nearest_max_offset_m: float | None

    @property
    def distances_m(self) -> np.ndarray:
        """(B,) float64 distance between the query and candidate sensors that each motion implies
        (m); inf where there is no motion."""
        distances = np.linalg.norm(self.motions[:, :3, 3], axis=1)
        return np.where(np.isfinite(distances), distances, np.inf)

    @property
    def ranking_scores(self) -> np.ndarray:
        """(B,) float64 what the ranking orders by: each score times its overlap."""
        return self.scores * self.overlaps

    def ranking(self, candidate_positions: np.ndarray | None = None) -> np.ndarray:
        """(B,) int64 candidate indices, best first: those whose ``ranking_scores`` are at least
        ``nearest_score_ratio`` x the best (and, with ``candidate_positions``, lying within
        ``nearest_max_offset_m`` of the top-ranked candidate) by ascending ``distances_m``, then
        the others by descending ranking score (stable for ties).

        Args:
            candidate_positions: optional (B, 3) candidate positions in one map frame (m).
        """
        scores = self.ranking_scores
        by_score = np.argsort(-scores, kind="stable").astype(np.int64)
        if len(by_score) == 0 or scores[by_score[0]] <= 0.0:
            return by_score
        close = scores[by_score] >= self.nearest_score_ratio * scores[by_score[0]]
        if candidate_positions is not None and self.nearest_max_offset_m is not None:
            positions = np.asarray(candidate_positions, dtype=np.float64)[by_score]
            close &= np.linalg.norm(positions - positions[0], axis=1) <= self.nearest_max_offset_m
        near = by_score[close]
        near = near[np.argsort(self.distances_m[near], kind="stable")]
        return np.concatenate([near, by_score[~close]])


_BLOCK_ELEMENTS = 1 << 18  # compatibility entries built at once (1 MiB of float32)


def _distance_factors(points: torch.Tensor, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, N, 5) left and (B, 5, N) right factors whose product is the (B, N, N) squared
    pairwise distances / scale^2 of (B, N, 3) points (Gram expansion).

    Points are centred first so that the expansion keeps float32 precision.
    """
    points = points - points.mean(dim=1, keepdim=True)
    squared = (points * points).sum(dim=2, keepdim=True)
    ones = torch.ones_like(squared)
    inv = 1.0 / (scale * scale)
    left = torch.cat([points * inv, squared * inv, ones * inv], dim=2)
    right = torch.cat([-2.0 * points, ones, squared], dim=2).transpose(1, 2).contiguous()
    return left, right


def _scaled_distances(points: torch.Tensor, scale: float) -> torch.Tensor:
    """(B, N, N) pairwise distances / scale of (B, N, 3) points."""
    left, right = _distance_factors(points, scale)
    return torch.bmm(left, right).clamp_(min=0.0).sqrt_()


def _compatibility(query_distances: torch.Tensor, matched: torch.Tensor, scale: float, out: torch.Tensor) -> torch.Tensor:
    """Fill ``out`` (B, N, N) with M_ij = max(0, 1 - (|p_i - p_j| / d - |q_i - q_j| / d)^2).

    Args:
        query_distances: (N, N) query keypoint distances / d.
        matched: (B, N, 3) each candidate's keypoints matched to the query keypoints.
        scale: d (m).
        out: (B, N, N) float32 buffer.

    Returns:
        (B, N) row sums of M (its product with a vector of ones).
    """
    left, right = _distance_factors(matched, scale)
    count, n = matched.shape[0], matched.shape[1]
    row_sums = torch.empty(count, n)
    one = torch.tensor(1.0)
    rows = max(1, _BLOCK_ELEMENTS // (count * n))
    for start in range(0, n, rows):
        block = out[:, start:start + rows]
        torch.bmm(left[:, start:start + rows], right, out=block)
        block.clamp_(min=0.0).sqrt_().sub_(query_distances[start:start + rows])
        torch.addcmul(one, block, block, value=-1.0, out=block).clamp_(min=0.0)  # 1 - x^2 in one pass
        torch.sum(block, dim=2, out=row_sums[:, start:start + rows])
    return row_sums


def _power_scores(compatibility: torch.Tensor, row_sums: torch.Tensor, iterations: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(B,) v^T M v / N and (B, N) unit eigenvectors v of the (B, N, N) matrices after
    ``iterations`` power iterations from ones; ``row_sums`` (B, N) is the first iteration's
    product M 1."""
    vector = row_sums[:, :, None]
    vector = vector / vector.norm(dim=1, keepdim=True).clamp_(min=1e-12)
    for _ in range(iterations - 1):
        vector = torch.bmm(compatibility, vector)
        vector = vector / vector.norm(dim=1, keepdim=True).clamp_(min=1e-12)
    scores = (vector * torch.bmm(compatibility, vector)).sum(dim=(1, 2)) / compatibility.shape[1]
    return scores, vector[:, :, 0]


def _consistent_motion(query_points: np.ndarray, matched_points: np.ndarray, weights: np.ndarray, weight_ratio: float) -> np.ndarray | None:
    """(4, 4) ``T_query_candidate``: the rigid motion (Kabsch) that maps the (N, 3) matched
    candidate points onto the (N, 3) query points, fitted on the pairs whose (N,) eigenvector
    weight is at least ``weight_ratio`` x the largest; None when fewer than 3, or when the points of
    either side lie on one line (e.g. many query keypoints matched to two candidate keypoints),
    which leaves the rotation about that line undetermined."""
    keep = weights >= weight_ratio * weights.max()
    if weights.max() <= 0.0 or not (spans_a_plane(matched_points[keep]) and spans_a_plane(query_points[keep])):
        return None
    return kabsch_transform(matched_points[keep], query_points[keep])


def _overlap(query_tree: cKDTree, candidate_points: np.ndarray, T_query_candidate: np.ndarray, radius_m: float) -> float:
    """Share of the (M, 3) candidate points (candidate frame) that lie within ``radius_m`` of a
    point of ``query_tree`` (query frame) once mapped by ``T_query_candidate``."""
    moved = candidate_points @ T_query_candidate[:3, :3].T + T_query_candidate[:3, 3]
    distances, _ = query_tree.query(moved, distance_upper_bound=radius_m)
    return float(np.mean(np.isfinite(distances)))


def _generator(state: dict) -> np.random.Generator:
    """A fresh generator that starts from ``state`` (``np.random.Generator.bit_generator.state``)."""
    generator = np.random.default_rng()
    generator.bit_generator.state = state
    return generator


class SpectralGV:
    """Scores candidates for one query; deterministic for a given ``config.seed``, and each
    candidate's subsamples (so its score, motion and overlap) are those it would get alone,
    whichever candidates are scored with it."""

    def __init__(self, config: SpectralGVConfig | None = None):
        self.config = config or SpectralGVConfig()

    def result(self, scores: np.ndarray, motions: np.ndarray, overlaps: np.ndarray, num_correspondences: int) -> SpectralGVResult:
        """A result of this scorer: the given (B,) scores, (B, 4, 4) motions, (B,) overlaps and N, with its ranking settings."""
        return SpectralGVResult(scores, motions, overlaps, num_correspondences, self.config.nearest_score_ratio, self.config.nearest_max_offset_m)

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
        motions = np.full((count, 4, 4), np.nan)
        overlaps = np.ones(count) if config.overlap_radius_m is None else np.zeros(count)
        keep = uniform_subsample(len(query_keypoints), config.num_points, rng)
        n = int(keep.shape[0])
        candidate_state = rng.bit_generator.state  # each candidate draws from here, as if it were the only one
        if n == 0:
            return self.result(scores, motions, overlaps, 0)
        query_tree = None if config.overlap_radius_m is None else cKDTree(np.asarray(query_keypoints, dtype=np.float64))
        query_points = torch.from_numpy(np.asarray(query_keypoints, dtype=np.float32)[keep])
        features = normalize_features(query_features[keep])
        query_distances = _scaled_distances(query_points[None], config.distance_m)[0]  # (N, N)

        matched = []  # (index, (Mc', 3) subsampled candidate keypoints, (N, 3) those matched to the query keypoints)
        for index, (keypoints, candidate) in enumerate(zip(candidate_keypoints, candidate_features)):
            if len(keypoints) == 0:
                continue
            subset = uniform_subsample(len(keypoints), config.candidate_points, _generator(candidate_state))
            nearest = nearest_neighbours(features, normalize_features(candidate[subset]))
            points = np.asarray(keypoints, dtype=np.float32)[subset]
            matched.append((index, points, points[nearest]))

        buffer = torch.empty(min(config.batch_size, max(len(matched), 1)), n, n)
        for start in range(0, len(matched), config.batch_size):
            block = matched[start:start + config.batch_size]
            compatibility = buffer[: len(block)]
            block_points = torch.from_numpy(np.stack([matched_points for _, _, matched_points in block]))
            row_sums = _compatibility(query_distances, block_points, config.distance_m, compatibility)
            block_scores, vectors = _power_scores(compatibility, row_sums, config.power_iterations)
            for (index, points, matched_points), value, weights in zip(block, block_scores.tolist(), vectors.numpy()):
                scores[index] = value
                T_query_candidate = _consistent_motion(query_points.numpy(), matched_points, weights, config.pose_weight_ratio)
                if T_query_candidate is None:
                    continue
                motions[index] = T_query_candidate
                if query_tree is not None:
                    # its own stream: the scores' subsamples stay as without the overlap
                    overlap_rng = np.random.default_rng([config.seed, 1])
                    sample = points[uniform_subsample(len(points), config.overlap_points, overlap_rng)]
                    overlaps[index] = _overlap(query_tree, sample, T_query_candidate, config.overlap_radius_m)
        return self.result(scores, motions, overlaps, n)

