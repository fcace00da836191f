"""Loops to another session, accepted once the query session's recent keyframes confirm them.

Across sessions there is no odometry prior, so a loop's only check is its own registration, and a
look-alike place elsewhere on the map (a repeated street, an identical bay) can pass it. The first
loop that joins a session also moves that session rigidly (salsa_core.pose_graph), so one wrong loop
misplaces all of it. A verified loop to another session is therefore accepted only when at least
``cross_session_confirmations`` loops to that session from this keyframe and the query session's
``cross_session_window_keyframes`` keyframes before it (by id; accepted or held back) agree on
where the query session lies.

Each loop places its query in the map frame through its match:
``T_map_query = T_map_match @ T_match_query``, where ``T_map_match`` is the match keyframe's latest
optimised pose (the pose graph's estimate), so that two loops to parts of the other session that its
own loops have corrected against each other still agree; a match without one is placed by its
``T_odom_sensor``. An earlier loop's placement carried along the query session's odometry,
``T_map_earlier @ inv(T_odom_earlier) @ T_odom_query``, agrees with this one when the two differ by
at most ``cross_session_agreement_m`` and ``cross_session_agreement_deg``. Loops of one query keyframe
do not confirm each other (the ambiguity gate compares those).

Once earlier loops have joined the two sessions, the caller's prediction of the loop's relative pose
(the pose graph's, built from those loops and the odometry) counts as one more agreeing placement
when the loop lies within the same tolerances of it.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from salsa_core.config.verification import IcpGatesConfig
from salsa_core.geometry import invert_transform, rotation_angle
from salsa_core.types import GateFailure, Keyframe, LoopDecision

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class _Placement:
    """Where one verified loop puts its query keyframe in another session.

    Attributes:
        query_id: the query keyframe.
        other_session: the match keyframe's session.
        T_map_query: (4, 4) the query's pose in the map frame, through its match.
        T_odom_query: (4, 4) the query's pose in its own session's odometry frame.
    """

    query_id: int
    other_session: int
    T_map_query: np.ndarray
    T_odom_query: np.ndarray


class CrossSessionConfirmation:
    """Holds back loops to another session until recent keyframes confirm them (stateful: feed
    the query keyframes of one session in time order).

    Args:
        gates: the ``cross_session_*`` fields are read.
    """

    def __init__(self, gates: IcpGatesConfig | None = None):
        self.gates = gates or IcpGatesConfig()
        self._placements: list[_Placement] = []

    def check(
        self,
        query: Keyframe,
        decisions: Sequence[LoopDecision],
        keyframes: Mapping[int, Keyframe],
        predicted: Mapping[int, np.ndarray] | None = None,
        T_map_match: Mapping[int, np.ndarray] | None = None,
    ) -> list[LoopDecision]:
        """The decisions, with unconfirmed accepted loops to other sessions turned into
        rejections (gate ``cross_session_confirmations``: the agreeing loops counted, this one
        and an agreeing prediction included, against the number required). Loops within the
        query's session pass as they are.

        Args:
            query: the query keyframe (``T_odom_sensor`` in its session's odometry frame).
            decisions: the verifier's decisions for it.
            keyframes: keyframe id -> keyframe, holding every decision's match.
            predicted: match keyframe id -> (4, 4) ``T_match_query`` the caller predicts from
                earlier loops between the two sessions; candidates without one are absent.
            T_map_match: match keyframe id -> (4, 4) its latest optimised pose in the map frame;
                a match absent here is placed by its ``T_odom_sensor``.
        """
        self._placements = [p for p in self._placements if 0 <= query.id - p.query_id <= self.gates.cross_session_window_keyframes]
        earlier = list(self._placements)
        result = []
        for decision in decisions:
            match = keyframes[decision.candidate.match_id]
            if not decision.accepted or match.session == query.session:
                result.append(decision)
                continue
            match_pose = (T_map_match or {}).get(match.id, match.T_odom_sensor)
            placement = _Placement(query.id, match.session, np.asarray(match_pose) @ decision.T_match_query, np.asarray(query.T_odom_sensor))
            self._placements.append(placement)
            agreeing = 1 + sum(self._agree(p, placement) for p in earlier if p.other_session == match.session and p.query_id != query.id)
            prior = (predicted or {}).get(decision.candidate.match_id)
            if prior is not None and self._within(invert_transform(prior) @ decision.T_match_query):
                agreeing += 1
            required = self.gates.cross_session_confirmations
            scores = {**decision.scores, "cross_session_agreeing": float(agreeing)}
            if agreeing >= required:
                result.append(replace(decision, scores=scores))
            else:
                failure = GateFailure("cross_session_confirmations", float(agreeing), float(required))
                result.append(replace(decision, accepted=False, scores=scores, failure=failure))
                logger.debug("loop %d -> %d held back: %d of %d agreeing placements", query.id, match.id, agreeing, required)
        return result

    def _agree(self, earlier: _Placement, current: _Placement) -> bool:
        carried = earlier.T_map_query @ invert_transform(earlier.T_odom_query) @ current.T_odom_query
        return self._within(invert_transform(carried) @ current.T_map_query)

    def _within(self, delta: np.ndarray) -> bool:
        """Whether the (4, 4) difference of two placements is within the agreement tolerances."""
        return bool(
            np.linalg.norm(delta[:3, 3]) <= self.gates.cross_session_agreement_m
            and np.degrees(rotation_angle(delta)) <= self.gates.cross_session_agreement_deg
        )
