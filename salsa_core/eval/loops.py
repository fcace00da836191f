"""Accepted loop closures against ground truth: precision, and recall over the true revisits."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from salsa_core.eval.revisits import nearest_past_distance
from salsa_core.types import LoopCandidate


@dataclass(frozen=True)
class LoopEvaluation:
    """How the accepted loops compare with the ground truth.

    A loop is true when the ground-truth distance between its two keyframes is at most
    ``true_radius_m``, false beyond ``false_radius_m``, ambiguous in between (not counted in the
    precision). A keyframe is a revisit when a keyframe stamped more than ``exclusion_s`` earlier
    lies within ``true_radius_m``; it is closed when it is the query of at least one true loop.

    Attributes:
        num_accepted, num_true, num_false, num_ambiguous: loop counts.
        precision: ``num_true / (num_true + num_false)``, 1.0 when neither.
        num_revisits, num_revisits_closed: revisit keyframes, and those closed.
        recall: ``num_revisits_closed / num_revisits``, 0.0 when there is no revisit.
        loop_distances_m: (num_accepted,) ground-truth distance per loop, in input order (m).
        is_true, is_false: (num_accepted,) bool per loop, in input order.
    """

    num_accepted: int
    num_true: int
    num_false: int
    num_ambiguous: int
    precision: float
    num_revisits: int
    num_revisits_closed: int
    recall: float
    loop_distances_m: np.ndarray
    is_true: np.ndarray
    is_false: np.ndarray


def evaluate_loops(
    loops: Sequence[LoopCandidate],
    ground_truth: Mapping[int, np.ndarray],
    stamps: Mapping[int, float],
    *,
    true_radius_m: float = 4.0,
    false_radius_m: float = 20.0,
    exclusion_s: float = 30.0,
) -> LoopEvaluation:
    """Score accepted loops (e.g. ``[d.candidate for d in decisions if d.accepted]``).

    Args:
        loops: accepted loops; only ``query_id`` and ``match_id`` are used.
        ground_truth: keyframe id -> (4, 4) ground-truth ``T_world_sensor`` (one world frame).
        stamps: keyframe id -> stamp (s), for the revisit exclusion window.
        true_radius_m, false_radius_m: radii of true and false loops (m).
        exclusion_s: earlier keyframes within this many seconds do not make a revisit (s).

    Raises:
        ValueError: ``false_radius_m < true_radius_m``. KeyError: a loop names a keyframe
            without ground truth.
    """
    if false_radius_m < true_radius_m:
        raise ValueError(f"false_radius_m ({false_radius_m}) must be >= true_radius_m ({true_radius_m})")
    missing = {i for loop in loops for i in (loop.query_id, loop.match_id)} - set(ground_truth)
    if missing:
        raise KeyError(f"no ground-truth pose for keyframes {sorted(missing)}")
    position = {i: np.asarray(T, dtype=np.float64)[:3, 3] for i, T in ground_truth.items()}
    distances = np.array([np.linalg.norm(position[loop.query_id] - position[loop.match_id]) for loop in loops], dtype=np.float64)
    is_true = distances <= true_radius_m
    is_false = distances > false_radius_m
    num_true, num_false = int(is_true.sum()), int(is_false.sum())

    ids = sorted(set(ground_truth) & set(stamps), key=lambda i: (stamps[i], i))
    nearest = nearest_past_distance(
        np.array([position[i] for i in ids]).reshape(-1, 3), np.array([stamps[i] for i in ids]), exclusion_s
    )
    revisits = {i for i, d in zip(ids, nearest) if d <= true_radius_m}
    closed = revisits & {loop.query_id for loop, true in zip(loops, is_true) if true}
    return LoopEvaluation(
        num_accepted=len(loops),
        num_true=num_true,
        num_false=num_false,
        num_ambiguous=len(loops) - num_true - num_false,
        precision=num_true / (num_true + num_false) if num_true + num_false else 1.0,
        num_revisits=len(revisits),
        num_revisits_closed=len(closed),
        recall=len(closed) / len(revisits) if revisits else 0.0,
        loop_distances_m=distances,
        is_true=is_true,
        is_false=is_false,
    )
