"""Accepted loop closures against ground truth: precision, recall over the true revisits, and the
error of their measured relative poses."""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from salsa_core.eval.revisits import nearest_past, nearest_past_distance
from salsa_core.geometry import invert_transform, rotation_angle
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
    queries: Collection[int] | None = None,
) -> LoopEvaluation:
    """Score accepted loops (e.g. ``[d.candidate for d in decisions if d.accepted]``).

    Args:
        loops: accepted loops; only ``query_id`` and ``match_id`` are used.
        ground_truth: keyframe id -> (4, 4) ground-truth ``T_world_sensor`` (one world frame).
        stamps: keyframe id -> stamp (s), for the revisit exclusion window.
        true_radius_m, false_radius_m: radii of true and false loops (m).
        exclusion_s: earlier keyframes within this many seconds do not make a revisit (s).
        queries: the keyframes that may count as revisits (e.g. a replayed session's, not those
            of a map it loaded, whose own loops it did not decide); None = every keyframe.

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
    revisits = {i for i, d in zip(ids, nearest) if d <= true_radius_m and (queries is None or i in queries)}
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


@dataclass(frozen=True)
class LoopPoseErrors:
    """How well the accepted loops' relative poses agree with the ground truth.

    A loop's error is that of its measured ``T_match_query`` against the ground-truth
    ``inv(T_world_match) @ T_world_query``: the translation norm (m) and the rotation angle (deg)
    of their difference. A loop is wrong when either exceeds its tolerance (by default the
    field's 6-DoF success bound, 2 m and 5 deg): such a factor pulls the graph away from the truth
    even when the two places do overlap.

    Attributes:
        translation_m, rotation_deg: (L,) error per loop with a measured pose, in input order.
        tolerance_m, tolerance_deg: the tolerances used.
    """

    translation_m: np.ndarray
    rotation_deg: np.ndarray
    tolerance_m: float
    tolerance_deg: float

    @property
    def is_wrong(self) -> np.ndarray:
        """(L,) bool per loop: beyond ``tolerance_m`` or ``tolerance_deg``."""
        return (self.translation_m > self.tolerance_m) | (self.rotation_deg > self.tolerance_deg)

    @property
    def num_wrong(self) -> int:
        """Loops beyond ``tolerance_m`` or ``tolerance_deg``."""
        return int(self.is_wrong.sum())

    def summary(self) -> dict:
        """Median and max errors (m, deg) and the wrong count; zeros when there is no loop."""
        t, r = self.translation_m, self.rotation_deg
        return {
            "loop_pose_error_median_m": float(np.median(t)) if t.size else 0.0,
            "loop_pose_error_max_m": float(t.max()) if t.size else 0.0,
            "loop_pose_error_median_deg": float(np.median(r)) if r.size else 0.0,
            "loop_pose_error_max_deg": float(r.max()) if r.size else 0.0,
            "loops_wrong_pose": self.num_wrong,
        }


def loop_pose_errors(
    loops: Sequence[tuple[LoopCandidate, np.ndarray]],
    ground_truth: Mapping[int, np.ndarray],
    *,
    tolerance_m: float = 2.0,
    tolerance_deg: float = 5.0,
) -> LoopPoseErrors:
    """Errors of measured loop poses (``(candidate, T_match_query)`` pairs) against ``ground_truth``
    (keyframe id -> (4, 4) ``T_world_sensor``).

    Raises:
        KeyError: a loop names a keyframe without ground truth.
    """
    translation, rotation = [], []
    for candidate, T_match_query in loops:
        if candidate.query_id not in ground_truth or candidate.match_id not in ground_truth:
            raise KeyError(f"no ground-truth pose for loop {candidate.query_id} -> {candidate.match_id}")
        T_true = invert_transform(np.asarray(ground_truth[candidate.match_id])) @ np.asarray(ground_truth[candidate.query_id])
        delta = invert_transform(T_true) @ np.asarray(T_match_query, dtype=np.float64)
        translation.append(float(np.linalg.norm(delta[:3, 3])))
        rotation.append(float(np.degrees(rotation_angle(delta))))
    t, r = np.array(translation, dtype=np.float64), np.array(rotation, dtype=np.float64)
    return LoopPoseErrors(t, r, tolerance_m, tolerance_deg)


def revisit_errors(
    ground_truth: Mapping[int, np.ndarray],
    estimates: Mapping[int, np.ndarray],
    stamps: Mapping[int, float],
    *,
    radius_m: float = 4.0,
    exclusion_s: float = 30.0,
) -> np.ndarray:
    """How consistent a trajectory is where it revisits a place: per revisit keyframe (one with a
    keyframe stamped more than ``exclusion_s`` earlier within ``radius_m`` by the ground truth),
    the error (m) of its estimated position relative to that nearest earlier keyframe.

    Loop closure exists to drive this to zero: odometry drift shows up here as the offset between
    two passes of the same street, whatever the global alignment.

    Args:
        ground_truth, estimates: keyframe id -> (4, 4) T_world_sensor (each in its own world frame).
        stamps: keyframe id -> stamp (s).

    Returns:
        (R,) float64 errors (m), one per revisit keyframe, in time order.
    """
    ids = sorted(set(ground_truth) & set(estimates) & set(stamps), key=lambda i: (stamps[i], i))
    if not ids:
        return np.zeros(0)
    truth = np.array([ground_truth[i] for i in ids], dtype=np.float64)
    estimate = np.array([estimates[i] for i in ids], dtype=np.float64)
    distance, earlier = nearest_past(truth[:, :3, 3], np.array([stamps[i] for i in ids], dtype=np.float64), exclusion_s)
    errors = [relative_position_error(truth[earlier[q]], truth[q], estimate[earlier[q]], estimate[q]) for q in np.flatnonzero(distance <= radius_m)]
    return np.array(errors, dtype=np.float64)


def relative_position_error(true_a: np.ndarray, true_b: np.ndarray, estimated_a: np.ndarray, estimated_b: np.ndarray) -> float:
    """How far (m) the estimate puts pose b from pose a, against the truth: the norm of the difference of
    the translations of ``inv(T_a) @ T_b``, truth and estimate (each pair (4, 4), in its own world frame)."""
    true_rel = invert_transform(true_a) @ true_b
    estimated_rel = invert_transform(estimated_a) @ estimated_b
    return float(np.linalg.norm(true_rel[:3, 3] - estimated_rel[:3, 3]))
