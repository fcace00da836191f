"""Which frames are positives and which are negatives of each query, from the poses alone.

Positives of a query: frames of the same place whose sensor lies within ``positive_radius_m``.
Time gaps apply within one sequence; with a maximum gap set (weak labels, whose poses drift
apart between sequences) positives come from the query's own sequence only.
Negatives: frames of another place, or of the same place beyond ``negative_radius_m``
(optionally only from the query's own sequence within a time window). Frames in between are
neither.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from salsa_core.config.train import TripletConfig
from salsa_core.train.datasets import TrainingSet


@dataclass(frozen=True)
class TripletIndex:
    """Positive lists and the negative rule of a training set.

    Attributes:
        positives: N arrays (P_i,) int64 sorted frame indices of each frame's positives.
        positions: (N, 3) float64 sensor positions (m), each in its place's world frame.
        places: (N,) int64 place id of each frame.
        stamps: (N,) float64 seconds.
        sequences: (N,) int64 sequence index of each frame.
        negative_radius_m: same-place frames closer than this are not negatives (m).
        max_negative_time_gap_s: negatives come from the query's own sequence within this time
            (s); None = any frame.
        self_positive: queries without positives use an augmented view of themselves.
    """

    positives: tuple[np.ndarray, ...]
    positions: np.ndarray
    places: np.ndarray
    stamps: np.ndarray
    sequences: np.ndarray
    negative_radius_m: float
    max_negative_time_gap_s: float | None
    self_positive: bool

    def __len__(self) -> int:
        return len(self.positives)

    @property
    def queries(self) -> np.ndarray:
        """(Q,) int64 frames that can be queries: with a positive, or every frame under self_positive."""
        if self.self_positive:
            return np.arange(len(self), dtype=np.int64)
        return np.array([i for i, p in enumerate(self.positives) if p.size], dtype=np.int64)

    def positive_choices(self, query: int) -> np.ndarray:
        """(P,) int64 frames usable as the query's positive (itself when it has none and self_positive)."""
        positives = self.positives[query]
        if positives.size == 0 and self.self_positive:
            return np.array([query], dtype=np.int64)
        return positives

    def negative_mask(self, queries: np.ndarray, candidates: np.ndarray) -> np.ndarray:
        """(Q, K) bool: candidate k is a valid negative of query q."""
        queries = np.asarray(queries, dtype=np.int64)
        candidates = np.asarray(candidates, dtype=np.int64)
        same_place = self.places[queries][:, None] == self.places[candidates][None, :]
        distance = np.linalg.norm(self.positions[queries][:, None, :] - self.positions[candidates][None, :, :], axis=2)
        valid = ~same_place | (distance > self.negative_radius_m)
        if self.max_negative_time_gap_s is not None:
            same_sequence = self.sequences[queries][:, None] == self.sequences[candidates][None, :]
            gap = np.abs(self.stamps[queries][:, None] - self.stamps[candidates][None, :])
            valid &= same_sequence & (gap <= self.max_negative_time_gap_s)
        return valid

    def positive_mask(self, queries: np.ndarray, candidates: np.ndarray) -> np.ndarray:
        """(Q, K) bool: candidate k is one of query q's positive choices."""
        return np.stack([np.isin(candidates, self.positive_choices(int(q))) for q in queries])


def build_triplet_index(training_set: TrainingSet, config: TripletConfig) -> TripletIndex:
    """Find every frame's positives with one KD-tree per place.

    Args:
        training_set: frames with positions, places and stamps.
        config: radii (m) and time gaps (s, compared within one sequence).

    Returns:
        The index; a frame is never its own positive.
    """
    positives: list[np.ndarray] = [np.zeros(0, dtype=np.int64)] * len(training_set)
    for place in np.unique(training_set.places):
        members = np.flatnonzero(training_set.places == place)
        tree = cKDTree(training_set.positions[members])
        for local, neighbours in enumerate(tree.query_ball_point(training_set.positions[members], config.positive_radius_m)):
            query = members[local]
            found = members[np.asarray(neighbours, dtype=np.int64)]
            same_sequence = training_set.sequence_of[found] == training_set.sequence_of[query]
            gap = np.abs(training_set.stamps[found] - training_set.stamps[query])
            keep = (found != query) & (~same_sequence | (gap >= config.min_positive_time_gap_s))
            if config.max_positive_time_gap_s is not None:
                keep &= same_sequence & (gap <= config.max_positive_time_gap_s)
            positives[query] = np.sort(found[keep])
    return TripletIndex(
        positives=tuple(positives),
        positions=training_set.positions,
        places=training_set.places,
        stamps=training_set.stamps,
        sequences=training_set.sequence_of,
        negative_radius_m=config.negative_radius_m,
        max_negative_time_gap_s=config.max_negative_time_gap_s,
        self_positive=config.self_positive,
    )
