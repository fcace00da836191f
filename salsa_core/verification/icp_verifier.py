"""The baseline verifier (Scan Context): ICP from the descriptor's yaw, then alignment gates.

Pose convention: the descriptor's ``yaw_rad`` is the yaw of ``T_match_query`` (rotation about
the sensor z axis taking query-sensor points into the match sensor frame). ICP starts from
``T_match_query = [Rz(yaw_rad) | 0]``; without a hint it starts from ``icp.yaw_seeds`` yaws evenly
spaced over 360 deg and keeps the one with the largest overlap. The query is ICP's fixed cloud
(KD-tree and normals built once per query, when a candidate first needs them); each candidate's points move onto it
(salsa_core.verification.seeded_icp).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

import numpy as np

from salsa_core.config.verification import IcpConfig, IcpGatesConfig
from salsa_core.types import Keyframe, LoopCandidate, LoopDecision
from salsa_core.verification.gates import ambiguity_check, per_candidate_odometry, prediction_failure
from salsa_core.verification.icp import LazyTarget
from salsa_core.verification.seeded_icp import align_from_seeds, yaw_seeds

logger = logging.getLogger(__name__)


class IcpVerifier:
    """Verifier protocol implementation for descriptors without local features."""

    def __init__(self, icp: IcpConfig | None = None, gates: IcpGatesConfig | None = None):
        self.icp = icp or IcpConfig()
        self.gates = gates or IcpGatesConfig()

    def verify(
        self,
        query: Keyframe,
        candidates: Sequence[tuple[Keyframe, LoopCandidate]],
        T_match_query_odom: Sequence[np.ndarray | None] | None = None,
    ) -> list[LoopDecision]:
        """See salsa_core.verification.base.Verifier; decisions keep the retrieval order.

        Every candidate is aligned and gated on its own, then the accepted ones must agree on
        where the query is (``icp_gates.max_ambiguity_m``).
        """
        priors = per_candidate_odometry(T_match_query_odom, len(candidates))
        if not candidates:
            return []
        fixed = LazyTarget(query.points, self.icp)
        decisions = [self.verify_candidate(fixed, match, candidate, prior) for (match, candidate), prior in zip(candidates, priors)]
        return ambiguity_check(decisions, [match for match, _ in candidates], priors, self.gates)

    def verify_candidate(self, query_target: LazyTarget, match: Keyframe, candidate: LoopCandidate, prior: np.ndarray | None) -> LoopDecision:
        """ICP from the yaw seeds and the gates for one candidate (no ambiguity check).

        Args:
            query_target: the query's points, prepared once per query.
            match: the candidate's keyframe.
            candidate: its retrieval entry (``match.yaw_rad`` seeds ICP).
            prior: the odometry-implied ``T_match_query``, or None.
        """
        scores: dict[str, float] = {}
        failure = prediction_failure(prior, self.gates, scores)
        if failure is not None:
            return LoopDecision(candidate, False, None, scores, failure)
        decision = align_from_seeds(query_target, match, candidate, yaw_seeds(candidate, self.icp.yaw_seeds), self.icp, self.gates, prior, scores)
        logger.debug("ICP verification %d -> %d: %s", candidate.query_id, candidate.match_id, decision.reason)
        return decision
