"""Partial hard negative mining with the current model's global descriptors.

Per subset of queries: one random positive per query and a random sample of frames are
described by the current model; each query takes its closest positive among the sampled
positives and its hardest (closest) valid negative among the sampled frames. A query is kept
only when that negative violates the margin (``d_neg < d_pos + margin``, squared L2): the
triplet would otherwise give no gradient.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from salsa_core.train.triplets import TripletIndex

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Triplet:
    """Frame indices (into the training set) of one training triplet."""

    query: int
    positive: int
    negative: int


@dataclass(frozen=True)
class SubsetPlan:
    """The frames one mining round needs descriptors of.

    Attributes:
        queries: (Q,) int64 query frames.
        positives: (P,) int64 unique sampled positive frames (one drawn per query).
        negatives: (K,) int64 unique sampled negative candidates.
    """

    queries: np.ndarray
    positives: np.ndarray
    negatives: np.ndarray

    @property
    def frames(self) -> np.ndarray:
        """(F,) int64 every frame to describe, sorted, each once."""
        return np.unique(np.concatenate([self.queries, self.positives, self.negatives]))


@dataclass(frozen=True)
class ClosestMatch:
    """Per row, the closest valid candidate.

    Attributes:
        index: (Q,) int64 candidate column, -1 when the row has no valid candidate.
        squared_distance: (Q,) float64 squared L2 distance to it, inf when none.
    """

    index: np.ndarray
    squared_distance: np.ndarray


@dataclass(frozen=True)
class MiningResult:
    """The triplets of one subset and why the others were skipped.

    Attributes:
        triplets: kept triplets, in query order.
        num_queries: queries in the subset.
        num_without_negative: queries with no valid negative among the sampled frames.
        num_easy: queries whose hardest negative already satisfies the margin.
    """

    triplets: tuple[Triplet, ...]
    num_queries: int
    num_without_negative: int
    num_easy: int

    @property
    def num_skipped(self) -> int:
        return self.num_queries - len(self.triplets)


def plan_subset(index: TripletIndex, queries: np.ndarray, num_negatives: int, rng: np.random.Generator) -> SubsetPlan:
    """Draw one positive per query and ``num_negatives`` candidate frames (without replacement).

    Raises:
        ValueError: a query has no positive choice.
    """
    queries = np.asarray(queries, dtype=np.int64)
    drawn = []
    for query in queries:
        choices = index.positive_choices(int(query))
        if choices.size == 0:
            raise ValueError(f"frame {int(query)} has no positive; pass only TripletIndex.queries as queries")
        drawn.append(choices[rng.integers(choices.size)])
    count = min(num_negatives, len(index))
    negatives = np.sort(rng.choice(len(index), size=count, replace=False)).astype(np.int64)
    return SubsetPlan(queries=queries, positives=np.unique(np.array(drawn, dtype=np.int64)), negatives=negatives)


def squared_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(Q, K) float64 squared L2 distances between rows of a (Q, D) and b (K, D)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    return np.maximum((a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T, 0.0)


def closest_valid(queries: np.ndarray, candidates: np.ndarray, valid: np.ndarray) -> ClosestMatch:
    """For each query row, the closest candidate row among the valid ones.

    Args:
        queries: (Q, D) descriptors.
        candidates: (K, D) descriptors.
        valid: (Q, K) bool.
    """
    distances = np.where(valid, squared_distances(queries, candidates), np.inf)
    if distances.shape[1] == 0:
        return ClosestMatch(np.full(distances.shape[0], -1, dtype=np.int64), np.full(distances.shape[0], np.inf))
    column = distances.argmin(axis=1)
    best = distances[np.arange(distances.shape[0]), column]
    return ClosestMatch(np.where(np.isfinite(best), column, -1).astype(np.int64), best)


def mine_triplets(
    plan: SubsetPlan,
    index: TripletIndex,
    descriptors: np.ndarray,
    frames: np.ndarray,
    margin: float,
) -> MiningResult:
    """Pick the closest positive and the hardest negative of every query of ``plan``.

    Args:
        plan: the subset.
        index: positives and the negative rule.
        descriptors: (F, D) float global descriptors of ``frames`` (not augmented).
        frames: (F,) int64 frame of each descriptor row; must cover ``plan.frames``.
        margin: triplet margin on squared L2 distances.

    Returns:
        The kept triplets and skip counts.
    """
    row = {int(f): i for i, f in enumerate(frames)}
    missing = [int(f) for f in plan.frames if int(f) not in row]
    if missing:
        raise ValueError(f"descriptors are missing for {len(missing)} frames of the plan, e.g. {missing[:5]}")

    def take(ids: np.ndarray) -> np.ndarray:
        return descriptors[[row[int(i)] for i in ids]]

    query_descriptors = take(plan.queries)
    positive = closest_valid(query_descriptors, take(plan.positives), index.positive_mask(plan.queries, plan.positives))
    negative = closest_valid(query_descriptors, take(plan.negatives), index.negative_mask(plan.queries, plan.negatives))
    has_negative = negative.index >= 0
    violating = has_negative & (negative.squared_distance < positive.squared_distance + margin)
    triplets = tuple(
        Triplet(int(q), int(plan.positives[p]), int(plan.negatives[n]))
        for q, p, n, keep in zip(plan.queries, positive.index, negative.index, violating)
        if keep
    )
    result = MiningResult(
        triplets=triplets,
        num_queries=int(plan.queries.size),
        num_without_negative=int((~has_negative).sum()),
        num_easy=int((has_negative & ~violating).sum()),
    )
    logger.debug("mined %d triplets from %d queries (%d easy, %d without negative)", len(triplets), result.num_queries, result.num_easy, result.num_without_negative)
    return result
