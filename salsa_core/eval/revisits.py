"""Ground-truth revisits: how close a scan comes to the scans recorded well before it."""

from __future__ import annotations

import numpy as np
from scipy.spatial.distance import cdist

_CHUNK = 512  # queries per block of the (chunk, N) distance matrix


def check_positions_stamps(positions: np.ndarray, stamps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validate (N, 3) positions (m) and (N,) non-decreasing stamps (s); returns float64 copies.

    Raises:
        ValueError: wrong shapes, non-finite values, or stamps that go back in time.
    """
    positions = np.asarray(positions, dtype=np.float64)
    stamps = np.asarray(stamps, dtype=np.float64)
    if positions.ndim != 2 or positions.shape[1] != 3 or stamps.shape != (positions.shape[0],):
        raise ValueError(f"expected positions (N, 3) and stamps (N,), got {positions.shape} and {stamps.shape}")
    if not (np.all(np.isfinite(positions)) and np.all(np.isfinite(stamps))):
        raise ValueError("positions and stamps must be finite")
    if np.any(np.diff(stamps) < 0):
        raise ValueError("stamps must be in time order (non-decreasing); sort the scans first")
    return positions, stamps


def nearest_past_distance(positions: np.ndarray, stamps: np.ndarray, exclusion_s: float) -> np.ndarray:
    """Per scan, the distance to the nearest scan stamped more than ``exclusion_s`` earlier.

    Args:
        positions: (N, 3) positions in metres, one world frame.
        stamps: (N,) non-decreasing stamps (s).
        exclusion_s: only scans with ``stamp < stamps[i] - exclusion_s`` count for scan i.

    Returns:
        (N,) float64 distances (m); inf where no earlier scan qualifies.
    """
    return nearest_past(positions, stamps, exclusion_s)[0]


def nearest_past(positions: np.ndarray, stamps: np.ndarray, exclusion_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Per scan, the nearest scan stamped more than ``exclusion_s`` earlier, and its distance.

    Same arguments as ``nearest_past_distance``. Memory stays bounded by blocks of
    ``_CHUNK`` queries.

    Returns:
        (N,) float64 distances (m), inf where no earlier scan qualifies; and (N,) int64 indices of
        those scans, -1 where none qualifies.
    """
    positions, stamps = check_positions_stamps(positions, stamps)
    n = positions.shape[0]
    num_past = np.searchsorted(stamps, stamps - exclusion_s, side="left")  # (N,) scans before the window
    nearest = np.full(n, np.inf)
    index = np.full(n, -1, dtype=np.int64)
    for start in range(0, n, _CHUNK):
        stop = min(start + _CHUNK, n)
        limit = int(num_past[stop - 1])
        if limit == 0:
            continue
        block = cdist(positions[start:stop], positions[:limit])  # (c, limit)
        block[np.arange(limit)[None, :] >= num_past[start:stop, None]] = np.inf
        best = block.argmin(axis=1)
        nearest[start:stop] = block[np.arange(stop - start), best]
        index[start:stop] = np.where(np.isfinite(nearest[start:stop]), best, -1)
    return nearest, index
