"""Acceptance gates shared by the verifiers: the odometry-implied distance (before registration),
post-ICP alignment, odometry agreement, and the ambiguity of a query's accepted candidates.

The per-candidate checks return the first GateFailure (gate = config field name, measured value,
threshold) or None, and write every number they looked at into the ``scores`` dict given.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from salsa_core.config.verification import IcpGatesConfig
from salsa_core.geometry import invert_transform, rotation_angle
from salsa_core.types import GateFailure, Keyframe, LoopDecision
from salsa_core.verification.icp import AlignmentQuality


@dataclass(frozen=True)
class OdometryCorrection:
    """How far a verified relative pose is from the odometry-implied one.

    Attributes:
        translation_m: norm of the translation of ``inv(T_odom) @ T_verified`` (m).
        rotation_deg: rotation angle of the same transform (deg).
    """

    translation_m: float
    rotation_deg: float


def odometry_correction(T_match_query: np.ndarray, T_match_query_odom: np.ndarray) -> OdometryCorrection:
    """Correction the loop implies: ``inv(T_match_query_odom) @ T_match_query`` (query frame).

    Args:
        T_match_query: (4, 4) verified pose, query sensor -> match sensor.
        T_match_query_odom: (4, 4) the same relative pose implied by odometry.
    """
    delta = invert_transform(T_match_query_odom) @ np.asarray(T_match_query, dtype=np.float64)
    return OdometryCorrection(float(np.linalg.norm(delta[:3, 3])), float(np.degrees(rotation_angle(delta))))


def alignment_failure(quality: AlignmentQuality, gates: IcpGatesConfig, scores: dict[str, float]) -> GateFailure | None:
    """Post-ICP gates, in order: min_correspondences, min_overlap, max_rmse_m, min_translation_constraint
    (skipped where the alignment has no such measure: point-to-point ICP)."""
    scores.update(icp_correspondences=float(quality.inliers), overlap=quality.overlap, rmse_m=quality.rmse_m)
    if np.isfinite(quality.translation_constraint):
        scores["translation_constraint"] = quality.translation_constraint
    if quality.inliers < gates.min_correspondences:
        return GateFailure("min_correspondences", float(quality.inliers), float(gates.min_correspondences))
    if quality.overlap < gates.min_overlap:
        return GateFailure("min_overlap", quality.overlap, gates.min_overlap)
    if quality.rmse_m > gates.max_rmse_m:
        return GateFailure("max_rmse_m", quality.rmse_m, gates.max_rmse_m)
    constraint = quality.translation_constraint
    if gates.min_translation_constraint is not None and np.isfinite(constraint) and constraint < gates.min_translation_constraint:
        return GateFailure("min_translation_constraint", constraint, gates.min_translation_constraint)
    return None


def odometry_failure(
    T_match_query: np.ndarray, T_match_query_odom: np.ndarray | None, gates: IcpGatesConfig, scores: dict[str, float]
) -> GateFailure | None:
    """Odometry-agreement gates max_correction_m, max_correction_deg; skipped when
    ``T_match_query_odom`` is None (odometry not trusted for this candidate)."""
    if T_match_query_odom is None:
        return None
    correction = odometry_correction(T_match_query, T_match_query_odom)
    scores.update(correction_m=correction.translation_m, correction_deg=correction.rotation_deg)
    if gates.max_correction_m is not None and correction.translation_m > gates.max_correction_m:
        return GateFailure("max_correction_m", correction.translation_m, gates.max_correction_m)
    if gates.max_correction_deg is not None and correction.rotation_deg > gates.max_correction_deg:
        return GateFailure("max_correction_deg", correction.rotation_deg, gates.max_correction_deg)
    return None


def prediction_failure(T_match_query_odom: np.ndarray | None, gates: IcpGatesConfig, scores: dict[str, float]) -> GateFailure | None:
    """Gate max_predicted_distance_m, checked before any registration: the odometry-implied
    distance between the two keyframes (m); skipped when ``T_match_query_odom`` is None."""
    if T_match_query_odom is None or gates.max_predicted_distance_m is None:
        return None
    distance = float(np.linalg.norm(np.asarray(T_match_query_odom, dtype=np.float64)[:3, 3]))
    scores["predicted_distance_m"] = distance
    if distance > gates.max_predicted_distance_m:
        return GateFailure("max_predicted_distance_m", distance, gates.max_predicted_distance_m)
    return None


def per_candidate_odometry(T_match_query_odom: Sequence[np.ndarray | None] | None, count: int) -> list[np.ndarray | None]:
    """Expand the verifiers' optional odometry argument to one entry per candidate.

    Each given prior is checked to be a finite (4, 4) matrix and returned as float64: a NaN prior
    would otherwise pass every odometry gate unseen (NaN compares False with any threshold), so the
    loop would be accepted as if the prediction agreed. Its rotation block is not checked for
    orthonormality: a pose graph's prediction from real reference poses departs from it by more
    than ``as_transform``'s tolerance (hku2's map poses did), and the gates read only its
    translation and rotation angle.

    Raises:
        ValueError: a sequence was given whose length differs from the number of candidates, or
            an entry is not a finite (4, 4) matrix.
    """
    if T_match_query_odom is None:
        return [None] * count
    priors = list(T_match_query_odom)
    if len(priors) != count:
        raise ValueError(f"T_match_query_odom has {len(priors)} entries for {count} candidates; pass one (or None) per candidate")
    checked: list[np.ndarray | None] = []
    for index, prior in enumerate(priors):
        if prior is None:
            checked.append(None)
            continue
        matrix = np.asarray(prior, dtype=np.float64)
        if matrix.shape != (4, 4) or not np.all(np.isfinite(matrix)):
            raise ValueError(
                f"T_match_query_odom[{index}] must be a finite (4, 4) transform, got shape {matrix.shape} "
                f"with {int(np.sum(~np.isfinite(matrix)))} non-finite entries; pass None for a candidate whose odometry-implied pose is not trustworthy"
            )
        checked.append(matrix)
    return checked


def _implied_query_position(decision: LoopDecision, match: Keyframe, prior: np.ndarray | None) -> np.ndarray:
    """(3,) query position the decision implies, in a frame shared by its group: the verified pose
    relative to the prediction (query frame) when a prior exists, else the match's odometry pose
    composed with ``T_match_query`` (that session's odometry frame)."""
    base = invert_transform(prior) if prior is not None else np.asarray(match.T_odom_sensor, dtype=np.float64)
    return (base @ decision.T_match_query)[:3, 3]


def ambiguity_check(
    decisions: Sequence[LoopDecision],
    matches: Sequence[Keyframe],
    priors: Sequence[np.ndarray | None],
    gates: IcpGatesConfig,
) -> list[LoopDecision]:
    """Reject the accepted decisions of a query whose accepted candidates disagree on where the
    query is (repeated geometry: corridors, identical bays, parking decks).

    Each accepted decision implies a query pose; within a group sharing a frame (candidates with an
    odometry prior, or the candidates of one session without one) the largest pairwise distance
    between implied query positions is that group's spread (m). The ambiguity of a decision is the
    spread of the group with priors, which is the query's own odometry (and of sessions already
    joined to it) and so judges every candidate, or, for a candidate of a session not joined yet,
    the larger of that and its own session's spread: look-alike places in a map the query cannot
    place yet do not refuse a loop that agrees with the query's odometry. Above
    ``gates.max_ambiguity_m`` the decision is turned into a rejection with gate ``max_ambiguity_m``;
    accepted decisions get the score ``ambiguity_m``. ``decisions``, ``matches`` and ``priors`` are
    aligned.
    """
    accepted = [i for i, d in enumerate(decisions) if d.accepted]
    if gates.max_ambiguity_m is None or len(accepted) < 2:
        return list(decisions)
    groups: dict[str, list[int]] = {}
    for i in accepted:
        groups.setdefault("prior" if priors[i] is not None else f"session {matches[i].session}", []).append(i)
    spread = {}
    for key, members in groups.items():
        stacked = np.stack([_implied_query_position(decisions[i], matches[i], priors[i]) for i in members])
        spread[key] = float(np.linalg.norm(stacked[:, None] - stacked[None], axis=2).max())
    result = list(decisions)
    for key, members in groups.items():
        ambiguity = max(spread.get("prior", 0.0), spread[key])
        for i in members:
            scores = {**decisions[i].scores, "ambiguity_m": ambiguity}
            if ambiguity > gates.max_ambiguity_m:
                failure = GateFailure("max_ambiguity_m", ambiguity, gates.max_ambiguity_m)
                result[i] = replace(decisions[i], accepted=False, scores=scores, failure=failure)
            else:
                result[i] = replace(decisions[i], scores=scores)
    return result
