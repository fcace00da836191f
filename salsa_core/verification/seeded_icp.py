"""ICP from one or more initial poses, then the post-ICP and odometry-agreement gates.

The last stage of both verifiers: the baseline (salsa_core.verification.icp_verifier) seeds ICP
with the descriptor's yaw, or with evenly spaced yaws, and the SALSA verifier
(salsa_core.verification.salsa_verifier) with RANSAC's pose or SpectralGV's motion. The query is
ICP's fixed cloud, prepared once per query (``LazyTarget``); the candidate's points move onto it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from salsa_core.config.verification import IcpConfig, IcpGatesConfig
from salsa_core.geometry import make_transform, yaw_matrix
from salsa_core.types import GateFailure, Keyframe, LoopCandidate, LoopDecision
from salsa_core.verification.gates import alignment_failure, odometry_failure
from salsa_core.verification.icp import LazyTarget, prepare_source, refine_match_pose


@dataclass(frozen=True)
class IcpSeed:
    """One initial pose for ICP.

    Attributes:
        T_match_query: (4, 4) float64 initial ``T_match_query`` (query sensor -> match sensor).
        scores: what to record in the decision's scores when this seed's alignment is kept
            (e.g. ``{"yaw_seed_rad": yaw}``).
    """

    T_match_query: np.ndarray
    scores: dict[str, float] = field(default_factory=dict)


def yaw_seeds(candidate: LoopCandidate, count: int, scores: dict[str, float] | None = None) -> list[IcpSeed]:
    """``T_match_query = [Rz(yaw) | 0]`` seeds: the yaw of the candidate's retrieval match
    (``DescriptorMatch.yaw_rad``, the yaw of ``T_match_query``), or without one ``count`` yaws
    evenly spaced over 360 deg. Each records ``yaw_seed_rad`` and ``scores``."""
    if candidate.match.yaw_rad is not None:
        yaws = [float(candidate.match.yaw_rad)]
    else:
        yaws = [float(yaw) for yaw in np.arange(count) * (2.0 * np.pi / count)]
    return [IcpSeed(make_transform(yaw_matrix(yaw)), {**(scores or {}), "yaw_seed_rad": yaw}) for yaw in yaws]


def align_from_seeds(
    query_target: LazyTarget,
    match: Keyframe,
    candidate: LoopCandidate,
    seeds: Sequence[IcpSeed],
    icp: IcpConfig,
    gates: IcpGatesConfig,
    prior: np.ndarray | None,
    scores: dict[str, float],
    initial_correspondence_m: float | None = None,
) -> LoopDecision:
    """ICP from each seed; the alignment with the largest overlap (then the smallest RMSE) is
    gated: ``min_correspondences``, ``min_overlap``, ``max_rmse_m``, then ``max_correction_m``
    and ``max_correction_deg`` where ``prior`` (the odometry-implied ``T_match_query``) is given.

    Args:
        query_target: the query's points, prepared once per query.
        match: the candidate's keyframe (its points in its sensor frame).
        candidate: its retrieval entry.
        seeds: at least one initial pose.
        icp: ICP settings.
        gates: the post-ICP and odometry gates.
        prior: (4, 4) odometry-implied ``T_match_query``, or None.
        scores: filled in place and kept in the decision.
        initial_correspondence_m: ICP's first correspondence distance (m); None =
            ``icp.initial_correspondence_m``.

    Returns:
        The decision; with no points to align (either cloud empty after preparation) it is
        refused at ``min_correspondences`` with no pose.
    """
    if not seeds:
        raise ValueError("align_from_seeds needs at least one initial pose")
    moving = prepare_source(match.points, icp)
    fixed = query_target.get()
    if fixed is None or len(moving) == 0:
        scores["icp_correspondences"] = 0.0
        return LoopDecision(candidate, False, None, scores, GateFailure("min_correspondences", 0.0, float(gates.min_correspondences)))
    best_seed, best = None, None
    for seed in seeds:
        trial = refine_match_pose(fixed, moving, seed.T_match_query, icp, gates.inlier_distance_m, initial_correspondence_m)
        if best is None or (trial.quality.overlap, -trial.quality.rmse_m) > (best.quality.overlap, -best.quality.rmse_m):
            best_seed, best = seed, trial
    scores.update(best_seed.scores)
    scores.update(icp_iterations=float(best.icp.iterations), icp_converged=float(best.icp.converged))
    failure = alignment_failure(best.quality, gates, scores) or odometry_failure(best.T_match_query, prior, gates, scores)
    return LoopDecision(candidate, failure is None, best.T_match_query, scores, failure)
