"""Correspondences in local-feature space (cosine similarity of L2-normalised features).

The similarity products run in torch: numpy's threaded BLAS slows down by an order of magnitude
when it competes with torch's OpenMP worker threads in the same process (measured on 2 cores).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

_ROW_BLOCK = 1024  # rows of the similarity matrix held at once: memory _ROW_BLOCK * Nt * 4 bytes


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


def nearest_neighbours(query_features: np.ndarray, reference_features: np.ndarray) -> np.ndarray:
    """For each query row, the index of the most similar reference row (cosine similarity).

    Args:
        query_features: (Nq, D) L2-normalised float32 (see normalize_features).
        reference_features: (Nr, D) L2-normalised float32, Nr >= 1.

    Returns:
        (Nq,) int64 indices into ``reference_features`` (ties: any of the best). Memory: 1024 * Nr * 4 bytes.
    """
    query = torch.from_numpy(np.ascontiguousarray(query_features, dtype=np.float32))
    reference = torch.from_numpy(np.ascontiguousarray(reference_features, dtype=np.float32))
    # torch.max(dim=1) measured several times faster than torch.argmax(dim=1) here
    nearest = [torch.max(block @ reference.T, dim=1).indices for block in torch.split(query, _ROW_BLOCK)]
    return torch.cat(nearest).numpy().astype(np.int64) if nearest else np.zeros(0, dtype=np.int64)


def mutual_nearest_neighbours(
    source_features: np.ndarray, target_features: np.ndarray, source_subset: np.ndarray | None = None
) -> Correspondences:
    """Pairs (i, j) where j is i's nearest target feature and i is j's nearest source feature.

    Args:
        source_features: (Ns, D) L2-normalised float32.
        target_features: (Nt, D) L2-normalised float32.
        source_subset: optional (S,) int64 indices of the source rows to match (e.g. a uniform
            subsample); the check back from the target still runs over all Ns source rows, so a
            pair is mutual at full resolution and every kept source row can find its true partner.

    Returns:
        Correspondences (indices into the full arrays), sorted by source index. Cost
        S * Nt + U * Ns similarities (U <= S distinct targets), in row blocks of 1024.
    """
    subset = np.arange(source_features.shape[0], dtype=np.int64) if source_subset is None else np.asarray(source_subset, dtype=np.int64)
    if subset.size == 0 or target_features.shape[0] == 0:
        empty = np.zeros(0, dtype=np.int64)
        return Correspondences(empty, empty)
    source_to_target = nearest_neighbours(source_features[subset], target_features)
    targets, inverse = np.unique(source_to_target, return_inverse=True)
    target_to_source = nearest_neighbours(target_features[targets], source_features)
    mutual = target_to_source[inverse] == subset
    order = np.argsort(subset[mutual], kind="stable")
    return Correspondences(subset[mutual][order], source_to_target[mutual][order])
