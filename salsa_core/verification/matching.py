"""Correspondences in local-feature space and uniform subsampling of keypoints."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_ROW_BLOCK = 1024  # rows of the similarity matrix held at once: memory _ROW_BLOCK * Nb * 4 bytes


@dataclass(frozen=True)
class Correspondences:
    """Index pairs between two keypoint sets.

    Attributes:
        source: (K,) int64 indices into the source (query) keypoints.
        target: (K,) int64 indices into the target (match) keypoints.
    """

    source: np.ndarray
    target: np.ndarray

    def __len__(self) -> int:
        return int(self.source.shape[0])


def normalize_features(features: np.ndarray) -> np.ndarray:
    """L2-normalise (N, D) features row-wise; returns (N, D) float32 (zero rows stay zero)."""
    features = np.asarray(features, dtype=np.float32)
    if features.ndim != 2:
        raise ValueError(f"features must have shape (N, D), got {features.shape}")
    norms = np.linalg.norm(features, axis=1, keepdims=True)
    return features / np.maximum(norms, np.finfo(np.float32).tiny)


def uniform_subsample(count: int, limit: int, rng: np.random.Generator) -> np.ndarray:
    """(min(count, limit),) int64 sorted indices drawn uniformly without replacement from range(count).

    Every point has the same chance of being kept (no truncation by input order).
    """
    if count <= limit:
        return np.arange(count, dtype=np.int64)
    return np.sort(rng.choice(count, size=limit, replace=False)).astype(np.int64)


def nearest_neighbours(query_features: np.ndarray, reference_features: np.ndarray) -> np.ndarray:
    """For each query row, the index of the most similar reference row (cosine similarity).

    Args:
        query_features: (Nq, D) L2-normalised float32 (see normalize_features).
        reference_features: (Nr, D) L2-normalised float32, Nr >= 1.

    Returns:
        (Nq,) int64 indices into ``reference_features``. Memory: Nq * Nr * 4 bytes.
    """
    return np.argmax(query_features @ reference_features.T, axis=1).astype(np.int64)


def mutual_nearest_neighbours(source_features: np.ndarray, target_features: np.ndarray) -> Correspondences:
    """Pairs (i, j) where j is i's nearest target feature and i is j's nearest source feature.

    Args:
        source_features: (Ns, D) L2-normalised float32.
        target_features: (Nt, D) L2-normalised float32.

    Returns:
        Correspondences with K <= min(Ns, Nt) pairs, sorted by source index. The similarity
        matrix is processed in row blocks: memory 1024 * Nt * 4 bytes.
    """
    ns, nt = source_features.shape[0], target_features.shape[0]
    if ns == 0 or nt == 0:
        empty = np.zeros(0, dtype=np.int64)
        return Correspondences(empty, empty)
    source_to_target = np.empty(ns, dtype=np.int64)
    best_similarity = np.full(nt, -np.inf, dtype=np.float32)
    target_to_source = np.zeros(nt, dtype=np.int64)
    for start in range(0, ns, _ROW_BLOCK):
        similarity = source_features[start:start + _ROW_BLOCK] @ target_features.T  # (b, Nt)
        source_to_target[start:start + similarity.shape[0]] = np.argmax(similarity, axis=1)
        block_best = np.argmax(similarity, axis=0)  # (Nt,)
        block_value = similarity[block_best, np.arange(nt)]
        improved = block_value > best_similarity
        best_similarity[improved] = block_value[improved]
        target_to_source[improved] = block_best[improved] + start
    source = np.arange(ns, dtype=np.int64)
    mutual = target_to_source[source_to_target] == source
    return Correspondences(source[mutual], source_to_target[mutual])
