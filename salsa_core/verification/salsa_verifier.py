"""The SALSA verifier: SpectralGV re-ranking -> RANSAC on local features -> ICP -> gates.

Order of the gates (the first that fails is recorded, with every score measured so far):
``max_predicted_distance_m`` where an odometry-implied pose is given (before SpectralGV: such a
candidate is neither scored nor ranked, so a far look-alike neither anchors the nearest-first
ranking nor takes one of the ``max_pose_candidates`` places; it follows the ranked candidates),
``min_sgv_score``, ``max_pose_candidates`` (re-ranked position), ``min_inliers`` and
``min_inlier_ratio`` (RANSAC; with ``icp_when_ransac_fails`` a candidate failing them is aligned by
ICP instead and goes on to the next gates: by ``icp_seed_when_ransac_fails``, from its view's yaw as
the baseline verifier does, from SpectralGV's rigid motion of its consistent correspondences, or from
both, the larger overlap kept), then the post-ICP ``icp_gates`` (``min_correspondences``,
``min_overlap``, ``max_rmse_m``) and the odometry agreement (``max_correction_m``,
``max_correction_deg``) where an odometry-implied pose is given. Then across the query's
candidates: ``max_ambiguity_m`` (accepted candidates must agree on where the query is). How many
of the accepted ones join the pose graph (``icp_gates.max_accepted``) the caller decides
(salsa_core.verification.loop_acceptance).

Each candidate is scored and aligned with the query view it was retrieved through (the scan as
seen, or turned: ``SalsaDescriptor.view``; a view's keypoints are in the query's sensor frame).
``T_match_query`` maps query-sensor points into the match sensor frame: RANSAC aligns the query's
keypoints to the match's, and ICP refines that pose on the keyframes' points (the query is ICP's
fixed cloud, prepared once per query when a candidate first reaches ICP; each candidate's points move onto it).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from salsa_core.config.verification import IcpConfig, IcpGatesConfig, RansacConfig, SalsaGatesConfig, SpectralGVConfig
from salsa_core.descriptor.salsa_descriptor import SalsaDescriptor
from salsa_core.geometry import invert_transform
from salsa_core.types import GateFailure, Keyframe, LoopCandidate, LoopDecision
from salsa_core.verification.gates import ambiguity_check, per_candidate_odometry, prediction_failure
from salsa_core.verification.icp import LazyTarget
from salsa_core.verification.matching import mutual_nearest_neighbours, normalize_features
from salsa_core.verification.ransac import RansacResult, ransac_pose
from salsa_core.verification.sampling import uniform_subsample
from salsa_core.verification.seeded_icp import IcpSeed, align_from_seeds, yaw_seeds
from salsa_core.verification.spectral_gv import SpectralGV, SpectralGVResult

logger = logging.getLogger(__name__)


def _salsa_descriptor(keyframe: Keyframe) -> SalsaDescriptor:
    if not isinstance(keyframe.descriptor, SalsaDescriptor):
        raise TypeError(
            f"keyframe {keyframe.id} carries {type(keyframe.descriptor).__name__}, not a SalsaDescriptor; "
            "the SALSA verifier needs SALSA keypoints and local features (use IcpVerifier for other descriptors)"
        )
    return keyframe.descriptor


def match_keypoints(query: SalsaDescriptor, match: SalsaDescriptor, config: RansacConfig) -> RansacResult:
    """RANSAC ``T_match_query`` from mutual nearest neighbours in local-feature space.

    ``config.num_points`` query keypoints, subsampled uniformly (seeded), are matched against all
    of the match's keypoints and checked back against all of the query's, so each kept query
    keypoint can still find its true partner (subsampling both sides would keep a true pair only
    when both of its points survive).
    """
    keep = uniform_subsample(len(query.keypoints), config.num_points, np.random.default_rng(config.seed))
    pairs = mutual_nearest_neighbours(normalize_features(query.local_features), normalize_features(match.local_features), keep)
    source = np.asarray(query.keypoints, dtype=np.float64)[pairs.source]
    target = np.asarray(match.keypoints, dtype=np.float64)[pairs.target]
    return ransac_pose(source, target, config)


@dataclass(frozen=True)
class ViewScores:
    """SpectralGV of a query's candidates, each through the query view it was retrieved through.

    Attributes:
        views: per candidate, that view of the query (``SalsaDescriptor.view``; keypoints in the
            query's sensor frame), one object per distinct view.
        sgv: the candidates' scores (``num_correspondences``: the smallest over the views).
    """

    views: list[SalsaDescriptor]
    sgv: SpectralGVResult


def score_through_views(scorer: SpectralGV, query: SalsaDescriptor, yaws: Sequence[float | None], matches: Sequence[SalsaDescriptor]) -> ViewScores:
    """SpectralGV score of each match against the query view turned closest to its yaw.

    Args:
        scorer: the SpectralGV settings.
        query: the query descriptor with its turned views.
        yaws: per match, the yaw of its retrieval match (``DescriptorMatch.yaw_rad``).
        matches: the candidates' descriptors.
    """
    groups: dict[float | None, list[int]] = {}
    for index, yaw in enumerate(yaws):
        groups.setdefault(yaw, []).append(index)
    views: list[SalsaDescriptor] = [query] * len(matches)
    scores = np.zeros(len(matches))
    motions = np.full((len(matches), 4, 4), np.nan)
    overlaps = np.ones(len(matches))
    correspondences = []
    for yaw, indices in groups.items():
        view = query.view(yaw)
        result = scorer.score(view.keypoints, view.local_features, [matches[i].keypoints for i in indices], [matches[i].local_features for i in indices])
        scores[indices] = result.scores
        motions[indices] = result.motions
        overlaps[indices] = result.overlaps
        correspondences.append(result.num_correspondences)
        for i in indices:
            views[i] = view
    return ViewScores(views, scorer.result(scores, motions, overlaps, min(correspondences, default=0)))


class SalsaVerifier:
    """Verifier protocol implementation for keyframes carrying a SalsaDescriptor."""

    def __init__(
        self,
        spectral_gv: SpectralGVConfig | None = None,
        ransac: RansacConfig | None = None,
        icp: IcpConfig | None = None,
        icp_gates: IcpGatesConfig | None = None,
        gates: SalsaGatesConfig | None = None,
    ):
        self.spectral_gv = SpectralGV(spectral_gv)
        self.ransac = ransac or RansacConfig()
        self.icp = icp or IcpConfig()
        self.icp_gates = icp_gates or IcpGatesConfig()
        self.gates = gates or SalsaGatesConfig()

    def verify(
        self,
        query: Keyframe,
        candidates: Sequence[tuple[Keyframe, LoopCandidate]],
        T_match_query_odom: Sequence[np.ndarray | None] | None = None,
    ) -> list[LoopDecision]:
        """See salsa_core.verification.base.Verifier; decisions come in SpectralGV order, the
        candidates refused by ``max_predicted_distance_m`` last (in their given order).

        Raises:
            TypeError: a keyframe does not carry a SalsaDescriptor.
        """
        priors = per_candidate_odometry(T_match_query_odom, len(candidates))
        if not candidates:
            return []
        query_descriptor = _salsa_descriptor(query)
        match_descriptors = [_salsa_descriptor(match) for match, _ in candidates]
        prior_scores: list[dict[str, float]] = [{} for _ in candidates]
        too_far = [prediction_failure(prior, self.icp_gates, scores) for prior, scores in zip(priors, prior_scores)]
        plausible = [index for index, failure in enumerate(too_far) if failure is None]
        scored = score_through_views(
            self.spectral_gv, query_descriptor, [candidates[i][1].match.yaw_rad for i in plausible], [match_descriptors[i] for i in plausible]
        )
        sgv = scored.sgv
        fixed = LazyTarget(query.points, self.icp)
        ranked = sgv.ranking(np.array([candidates[i][0].T_odom_sensor[:3, 3] for i in plausible]).reshape(-1, 3))
        distances_m = sgv.distances_m  # derived from the motions: taken once per query
        decisions, order = [], []
        for position, slot in enumerate(ranked):
            index = plausible[slot]
            match, candidate = candidates[index]
            scores = {**prior_scores[index], "sgv_score": float(sgv.scores[slot]), "sgv_overlap": float(sgv.overlaps[slot]), "sgv_rank": float(position)}
            if np.isfinite(distances_m[slot]):
                scores["sgv_distance_m"] = float(distances_m[slot])
            failure = self._ranking_failure(scores["sgv_score"], position)
            if failure is not None:
                decisions.append(LoopDecision(candidate, False, None, scores, failure))
            else:
                decisions.append(
                    self._verify_pose(candidate, scored.views[slot], match_descriptors[index], fixed, match, priors[index], scores, sgv.motions[slot])
                )
            order.append(index)
        for index, failure in enumerate(too_far):
            if failure is not None:
                decisions.append(LoopDecision(candidates[index][1], False, None, prior_scores[index], failure))
                order.append(index)
        decisions = ambiguity_check(decisions, [candidates[i][0] for i in order], [priors[i] for i in order], self.icp_gates)
        for decision in decisions:
            logger.debug("SALSA verification %d -> %d: %s", decision.candidate.query_id, decision.candidate.match_id, decision.reason)
        return decisions

    def _ranking_failure(self, sgv_score: float, position: int) -> GateFailure | None:
        """Gates decided before any pose is estimated: SpectralGV score and re-ranked position."""
        if sgv_score < self.gates.min_sgv_score:
            return GateFailure("min_sgv_score", sgv_score, self.gates.min_sgv_score)
        if position >= self.gates.max_pose_candidates:
            return GateFailure("max_pose_candidates", float(position), float(self.gates.max_pose_candidates))
        return None

    def _verify_pose(
        self,
        candidate: LoopCandidate,
        query: SalsaDescriptor,
        match: SalsaDescriptor,
        query_target: LazyTarget,
        match_keyframe: Keyframe,
        prior: np.ndarray | None,
        scores: dict[str, float],
        T_query_match_sgv: np.ndarray,
    ) -> LoopDecision:
        """RANSAC, its gates, ICP refinement and the post-ICP gates; fills ``scores``.
        ``T_query_match_sgv``: (4, 4) SpectralGV's motion of this candidate (NaN without one)."""
        ransac = match_keypoints(query, match, self.ransac)
        scores.update(
            correspondences=float(ransac.num_correspondences),
            inliers=float(ransac.num_inliers),
            inlier_ratio=ransac.inlier_ratio,
            ransac_iterations=float(ransac.iterations),
        )
        T_ransac = ransac.T_target_source
        ransac_failure = None
        if T_ransac is None or ransac.num_inliers < self.gates.min_inliers:
            ransac_failure = GateFailure("min_inliers", float(ransac.num_inliers), float(self.gates.min_inliers))
        elif ransac.inlier_ratio < self.gates.min_inlier_ratio:
            ransac_failure = GateFailure("min_inlier_ratio", ransac.inlier_ratio, self.gates.min_inlier_ratio)
        if ransac_failure is None:
            seed = IcpSeed(T_ransac)
            return align_from_seeds(query_target, match_keyframe, candidate, [seed], self.icp, self.icp_gates, prior, scores, self.icp.refine_correspondence_m)
        if not self.gates.icp_when_ransac_fails:
            return LoopDecision(candidate, False, T_ransac, scores, ransac_failure)
        return align_from_seeds(
            query_target, match_keyframe, candidate, self._fallback_seeds(candidate, T_query_match_sgv), self.icp, self.icp_gates, prior, scores
        )

    def _fallback_seeds(self, candidate: LoopCandidate, T_query_match_sgv: np.ndarray) -> list[IcpSeed]:
        """Where ICP starts for a candidate that failed RANSAC's gates (``icp_seed_when_ransac_fails``):
        SpectralGV's motion (4, 4) ``T_query_match_sgv`` where it has one, the view's yaw, or both."""
        seeds = []
        if self.gates.icp_seed_when_ransac_fails in ("spectral_gv", "both") and np.all(np.isfinite(T_query_match_sgv)):
            seeds.append(IcpSeed(invert_transform(T_query_match_sgv), {"icp_from_sgv": 1.0}))
        if not seeds or self.gates.icp_seed_when_ransac_fails == "both":
            seeds += yaw_seeds(candidate, self.icp.yaw_seeds, {"icp_from_yaw": 1.0})
        return seeds
