"""Uniform random subsampling of point / keypoint indices (never truncation by input order)."""

from __future__ import annotations

import numpy as np


def uniform_subsample(count: int, limit: int, rng: np.random.Generator) -> np.ndarray:
    """(min(count, limit),) int64 sorted indices drawn uniformly without replacement from range(count).

    Every point has the same chance of being kept, whatever the input order (voxel hash order,
    scan order), so no region of a cloud is favoured.
    """
    if count <= limit:
        return np.arange(count, dtype=np.int64)
    return np.sort(rng.choice(count, size=limit, replace=False)).astype(np.int64)
