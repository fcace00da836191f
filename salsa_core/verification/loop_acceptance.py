"""A keyframe's loop decisions as the pose graph takes them: the verifier's decisions on its
retrieval candidates, then the cross-session confirmation (salsa_core.verification.session_loops),
then the ``icp_gates.max_accepted`` limit. The keyframe backend and ``salsa evaluate --verify``
both decide through ``LoopAcceptance`` and add every decision still accepted to their pose graph,
so the loops they report are the graph's loops.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import replace

import numpy as np

from salsa_core.config.verification import IcpGatesConfig
from salsa_core.types import GateFailure, Keyframe, LoopCandidate, LoopDecision
from salsa_core.verification.base import Verifier
from salsa_core.verification.session_loops import CrossSessionConfirmation


class LoopAcceptance:
    """Verifier -> cross-session confirmation -> ``max_accepted`` (stateful through the
    confirmation: feed the query keyframes of one session in time order).

    Args:
        verifier: decides each candidate (``salsa_core.factories.make_verifier``).
        gates: ``max_accepted`` and the ``cross_session_*`` fields are read.
    """

    def __init__(self, verifier: Verifier, gates: IcpGatesConfig):
        self.gates = gates
        self._verifier = verifier
        self._confirmation = CrossSessionConfirmation(gates)

    def decide(
        self,
        query: Keyframe,
        candidates: Sequence[tuple[Keyframe, LoopCandidate]],
        keyframes: Mapping[int, Keyframe],
        T_match_query_odom: Sequence[np.ndarray | None],
        T_map_match: Sequence[np.ndarray] | None = None,
    ) -> list[LoopDecision]:
        """One decision per candidate, in the verifier's order; at most ``max_accepted`` accepted.

        Args:
            query: the query keyframe (``T_odom_sensor`` in its session's odometry frame).
            candidates: (match keyframe, retrieval candidate) pairs, best retrieval rank first.
            keyframes: keyframe id -> keyframe, holding every candidate's match.
            T_match_query_odom: per candidate, the (4, 4) ``T_match_query`` the pose graph
                predicts, or None where it has none (another session not yet joined).
            T_map_match: per candidate, the (4, 4) latest optimised pose of its match in the map
                frame, which places a loop to another session; None = the matches' odometry poses.
        """
        decisions = self._verifier.verify(query, candidates, T_match_query_odom)
        priors = {c.match_id: T for (_, c), T in zip(candidates, T_match_query_odom) if T is not None}
        placed = {} if T_map_match is None else {c.match_id: T for (_, c), T in zip(candidates, T_map_match)}
        decisions = self._confirmation.check(query, decisions, keyframes, priors, placed)
        return limit_accepted(decisions, self.gates.max_accepted)


def limit_accepted(decisions: Sequence[LoopDecision], max_accepted: int) -> list[LoopDecision]:
    """The decisions, the accepted ones after the first ``max_accepted`` turned into rejections
    (gate ``max_accepted``: the loops kept before it, against the limit); the order is kept."""
    kept, limited = 0, []
    for decision in decisions:
        if decision.accepted and kept >= max_accepted:
            decision = replace(decision, accepted=False, failure=GateFailure("max_accepted", float(kept), float(max_accepted)))
        kept += decision.accepted
        limited.append(decision)
    return limited
