"""Correspondences in local-feature space (cosine similarity of L2-normalised features).

The similarity products run in torch: numpy's threaded BLAS slows down by an order of magnitude
when it competes with torch's OpenMP worker threads in the same process (measured on 2 cores).
The row-wise arg-max runs in numpy, several times faster than torch.max(dim=1) on the same block
(measured: 0.5 ms against 2.4 ms for 1000 x 3000 similarities), on blocks small enough to stay
in cache.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

_BLOCK_ELEMENTS = 1 << 18  # similarities held at once (1 MiB of float32): rows per block = this // Nr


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
        (Nq,) int64 indices into ``reference_features`` (ties: the first of the best). Memory:
        one block of max(8, 2^18 // Nr) rows x Nr similarities (about 1 MiB of float32).
    """
    query = torch.from_numpy(np.ascontiguousarray(query_features, dtype=np.float32))
    reference_t = torch.from_numpy(np.ascontiguousarray(np.asarray(reference_features, dtype=np.float32).T))  # (D, Nr)
    count, width = query.shape[0], reference_t.shape[1]
    nearest = np.zeros(count, dtype=np.int64)
    if count == 0:
        return nearest
    rows = min(count, max(8, _BLOCK_ELEMENTS // width))
    block = np.empty((rows, width), dtype=np.float32)
    block_t = torch.from_numpy(block)  # shares memory: torch writes the products, numpy reads them
    for start in range(0, count, rows):
        stop = min(start + rows, count)
        torch.mm(query[start:stop], reference_t, out=block_t[: stop - start])
        nearest[start:stop] = block[: stop - start].argmax(axis=1)
    return nearest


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
        S * Nt + U * Ns similarities (U <= S distinct targets), in blocks of about 1 MiB.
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
