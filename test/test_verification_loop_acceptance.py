"""The pose graph's loops of a keyframe: the verifier's accepted decisions, less the loops to
another session that nearby keyframes have not confirmed, then at most ``max_accepted``."""

import numpy as np

from salsa_core.config.verification import IcpGatesConfig
from salsa_core.geometry import invert_transform, make_transform, yaw_matrix
from salsa_core.types import DescriptorMatch, Keyframe, LoopCandidate, LoopDecision
from salsa_core.verification.loop_acceptance import LoopAcceptance

T_MAP_LIVE = make_transform(yaw_matrix(0.4), [30.0, -12.0, 0.5])


def keyframe(id_: int, x_m: float, session: int) -> Keyframe:
    return Keyframe(id_, float(id_), make_transform(yaw_matrix(0.1 * session), [x_m, 0.0, 0.0]), np.zeros((0, 3), np.float32), session=session)


class AcceptsAll:
    """A verifier that accepts every candidate, with the pose that places the live session at T_MAP_LIVE."""

    def __init__(self, keyframes):
        self.keyframes, self.calls = keyframes, []

    def verify(self, query, candidates, T_match_query_odom=None):
        self.calls.append((query.id, [c.match_id for _, c in candidates], list(T_match_query_odom)))
        decisions = []
        for match, c in candidates:
            T_world_match = T_MAP_LIVE @ match.T_odom_sensor if match.session == 0 else match.T_odom_sensor
            T_match_query = invert_transform(T_world_match) @ T_MAP_LIVE @ query.T_odom_sensor
            decisions.append(LoopDecision(c, True, T_match_query, {}))
        return decisions


def candidates(query: Keyframe, keyframes, ids):
    return [(keyframes[i], LoopCandidate(query.id, i, rank, DescriptorMatch(0.1))) for rank, i in enumerate(ids)]


def test_a_held_back_loop_to_the_map_leaves_room_for_one_within_the_session():
    keyframes = {1: keyframe(1, 4.0, session=1), 50: keyframe(50, 2.0, session=0)}
    query = keyframe(60, 3.0, session=0)
    keyframes[60] = query
    verifier = AcceptsAll(keyframes)
    acceptance = LoopAcceptance(verifier, IcpGatesConfig(max_accepted=1))
    decisions = acceptance.decide(query, candidates(query, keyframes, [1, 50]), keyframes, [None, np.eye(4)])
    assert [d.accepted for d in decisions] == [False, True]
    assert decisions[0].failure.gate == "cross_session_confirmations"
    assert verifier.calls[0][0] == 60 and verifier.calls[0][1] == [1, 50]
    assert verifier.calls[0][2][0] is None and np.array_equal(verifier.calls[0][2][1], np.eye(4))


def test_the_limit_counts_the_confirmed_loops_only():
    keyframes = {i: keyframe(i, 4.0 * i, session=1) for i in range(3)}
    acceptance = LoopAcceptance(AcceptsAll(keyframes), IcpGatesConfig(max_accepted=1))
    first, second = keyframe(100, 1.0, session=0), keyframe(101, 3.0, session=0)
    held = acceptance.decide(first, candidates(first, keyframes, [0]), keyframes, [None])
    assert not held[0].accepted
    decisions = acceptance.decide(second, candidates(second, keyframes, [1, 2]), keyframes, [None, None])
    assert [d.accepted for d in decisions] == [True, False]
    assert decisions[1].failure.gate == "max_accepted" and decisions[1].failure.value == 1.0
    assert decisions[0].scores["cross_session_agreeing"] == 2.0


def test_a_prediction_that_agrees_confirms_a_loop_to_the_map_at_once():
    keyframes = {1: keyframe(1, 4.0, session=1)}
    query = keyframe(60, 3.0, session=0)
    acceptance = LoopAcceptance(AcceptsAll(keyframes), IcpGatesConfig())
    T_match_query = invert_transform(keyframes[1].T_odom_sensor) @ T_MAP_LIVE @ query.T_odom_sensor
    (decision,) = acceptance.decide(query, candidates(query, keyframes, [1]), keyframes, [T_match_query])
    assert decision.accepted and decision.scores["cross_session_agreeing"] == 2.0


def test_loops_to_the_map_are_placed_by_the_matches_optimised_poses_given_per_candidate():
    """Map keyframe 2's odometry pose is 3 m off its optimised one; the verifier measures against the
    optimised poses. With them the second loop agrees with the first; with the odometry poses it does not."""
    optimised = {i: keyframe(i, 4.0 * i, session=1).T_odom_sensor for i in range(3)}
    keyframes = {i: Keyframe(i, float(i), make_transform(np.eye(3), [3.0 * (i == 2), 0.0, 0.0]) @ T, np.zeros((0, 3), np.float32), session=1) for i, T in optimised.items()}

    class AgainstOptimised(AcceptsAll):
        def verify(self, query, candidates, T_match_query_odom=None):
            return [LoopDecision(c, True, invert_transform(optimised[c.match_id]) @ T_MAP_LIVE @ query.T_odom_sensor, {}) for _, c in candidates]

    first, second = keyframe(100, 1.0, session=0), keyframe(101, 3.0, session=0)
    outcomes = []
    for placed in (False, True):
        acceptance = LoopAcceptance(AgainstOptimised(keyframes), IcpGatesConfig())
        acceptance.decide(first, candidates(first, keyframes, [0]), keyframes, [None], [optimised[0]] if placed else None)
        (decision,) = acceptance.decide(second, candidates(second, keyframes, [2]), keyframes, [None], [optimised[2]] if placed else None)
        outcomes.append(decision.accepted)
    assert outcomes == [False, True]
