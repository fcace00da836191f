"""Loops to another session wait for a second loop from a nearby keyframe, or the caller's
prediction, that places the query session alike; loops within a session pass untouched."""

import numpy as np
import pytest

from salsa_core.config.verification import IcpGatesConfig
from salsa_core.geometry import invert_transform, make_transform, yaw_matrix
from salsa_core.types import DescriptorMatch, GateFailure, Keyframe, LoopCandidate, LoopDecision
from salsa_core.verification.session_loops import CrossSessionConfirmation

T_MAP_LIVE = make_transform(yaw_matrix(0.4), [30.0, -12.0, 0.5])
"""Where the live session's odometry frame lies in the map session's (the truth of the tests)."""


def pose(x_m: float, yaw_rad: float = 0.0) -> np.ndarray:
    return make_transform(yaw_matrix(yaw_rad), [x_m, 0.0, 0.0])


def map_keyframes() -> dict[int, Keyframe]:
    """Session 1 (the map): keyframes 0..9 every 4 m along its x axis; 100 is session 0's own."""
    keyframes = {i: Keyframe(i, float(i), pose(4.0 * i), np.zeros((0, 3), np.float32), session=1) for i in range(10)}
    keyframes[100] = Keyframe(100, 100.0, pose(0.0), np.zeros((0, 3), np.float32), session=0)
    return keyframes


def loop(query: Keyframe, match: Keyframe, T_map_live: np.ndarray = T_MAP_LIVE, accepted: bool = True) -> LoopDecision:
    """A decision whose T_match_query places the live odometry frame at ``T_map_live`` in the map."""
    T_match_query = invert_transform(match.T_odom_sensor) @ T_map_live @ query.T_odom_sensor
    candidate = LoopCandidate(query.id, match.id, 0, DescriptorMatch(0.1))
    return LoopDecision(candidate, accepted, T_match_query if accepted else None, {}, None if accepted else GateFailure("min_overlap", 0.1, 0.5))


def live(id_: int, x_m: float) -> Keyframe:
    return Keyframe(id_, float(id_), pose(x_m, 0.1), np.zeros((0, 3), np.float32), session=0)


def test_the_first_loop_waits_and_an_agreeing_second_one_is_accepted():
    keyframes, gate = map_keyframes(), CrossSessionConfirmation()
    first, second = live(200, 1.0), live(201, 3.0)
    (held,) = gate.check(first, [loop(first, keyframes[2])], keyframes)
    assert not held.accepted and held.failure == GateFailure("cross_session_confirmations", 1.0, 2.0)
    (accepted,) = gate.check(second, [loop(second, keyframes[3])], keyframes)
    assert accepted.accepted and accepted.scores["cross_session_agreeing"] == 2.0
    np.testing.assert_allclose(accepted.T_match_query, loop(second, keyframes[3]).T_match_query)


@pytest.mark.parametrize("shift_m, yaw_deg", [(2.0, 0.0), (0.0, 5.0)])
def test_a_look_alike_that_places_the_session_elsewhere_confirms_nothing(shift_m, yaw_deg):
    keyframes, gate = map_keyframes(), CrossSessionConfirmation()
    first, second, third = live(200, 1.0), live(201, 3.0), live(202, 5.0)
    elsewhere = make_transform(yaw_matrix(np.radians(yaw_deg)), [shift_m, 0.0, 0.0]) @ T_MAP_LIVE
    gate.check(first, [loop(first, keyframes[2])], keyframes)
    (wrong,) = gate.check(second, [loop(second, keyframes[7], elsewhere)], keyframes)
    assert not wrong.accepted and wrong.failure.gate == "cross_session_confirmations"
    (right,) = gate.check(third, [loop(third, keyframes[4])], keyframes)  # confirmed by the first, not by the look-alike
    assert right.accepted and right.scores["cross_session_agreeing"] == 2.0


def test_loops_of_one_keyframe_do_not_confirm_each_other_and_old_ones_fall_out_of_the_window():
    keyframes = map_keyframes()
    gate = CrossSessionConfirmation(IcpGatesConfig(cross_session_window_keyframes=5))
    query = live(200, 1.0)
    both = gate.check(query, [loop(query, keyframes[2]), loop(query, keyframes[3])], keyframes)
    assert [d.accepted for d in both] == [False, False]
    late = live(206, 13.0)  # 6 keyframes later: beyond the window of 5
    (decision,) = gate.check(late, [loop(late, keyframes[5])], keyframes)
    assert not decision.accepted and decision.failure.value == 1.0


def test_same_session_loops_and_rejections_pass_untouched_and_one_confirmation_accepts_at_once():
    keyframes, gate = map_keyframes(), CrossSessionConfirmation()
    query = live(200, 1.0)
    own = loop(query, keyframes[100], T_map_live=np.eye(4))
    refused = loop(query, keyframes[2], accepted=False)
    assert gate.check(query, [own, refused], keyframes) == [own, refused]
    at_once = CrossSessionConfirmation(IcpGatesConfig(cross_session_confirmations=1))
    (decision,) = at_once.check(query, [loop(query, keyframes[2])], keyframes)
    assert decision.accepted


@pytest.mark.parametrize("prior_offset_m, accepted", [(0.3, True), (2.0, False)])
def test_an_agreeing_prediction_confirms_a_loop_on_its_own_and_a_disagreeing_one_does_not(prior_offset_m, accepted):
    keyframes, gate = map_keyframes(), CrossSessionConfirmation()
    query, match = live(200, 1.0), keyframes[2]
    T_map_predicted = make_transform(np.eye(3), [prior_offset_m, 0.0, 0.0]) @ T_MAP_LIVE
    prior = invert_transform(match.T_odom_sensor) @ T_map_predicted @ query.T_odom_sensor
    (decision,) = gate.check(query, [loop(query, match)], keyframes, {match.id: prior})
    assert decision.accepted is accepted
    assert decision.scores["cross_session_agreeing"] == (2.0 if accepted else 1.0)


def test_a_prediction_for_another_candidate_confirms_nothing():
    keyframes, gate = map_keyframes(), CrossSessionConfirmation()
    query = live(200, 1.0)
    prior = invert_transform(keyframes[3].T_odom_sensor) @ T_MAP_LIVE @ query.T_odom_sensor
    (decision,) = gate.check(query, [loop(query, keyframes[2])], keyframes, {3: prior})
    assert not decision.accepted


def test_loops_to_two_passes_of_the_map_that_its_own_loops_corrected_agree_through_the_corrected_poses():
    """The map drove its street twice (keyframes 0..9, then 10..19 back over them) and its odometry
    had drifted 3 m by the second pass, which the map's own loops corrected. Two live keyframes that
    match one pass each place the live session alike only through the corrected poses."""
    drift = make_transform(yaw_matrix(0.02), [3.0, 0.0, 0.0])
    keyframes = map_keyframes()
    T_map_match = {i: kf.T_odom_sensor for i, kf in keyframes.items() if kf.session == 1}
    for i in range(10, 20):
        T_map_match[i] = pose(4.0 * (19 - i), np.pi)
        keyframes[i] = Keyframe(i, float(i), drift @ T_map_match[i], np.zeros((0, 3), np.float32), session=1)
    first, second = live(200, 1.0), live(201, 3.0)

    def truthful(query, match):
        T_match_query = invert_transform(T_map_match[match.id]) @ T_MAP_LIVE @ query.T_odom_sensor
        return LoopDecision(LoopCandidate(query.id, match.id, 0, DescriptorMatch(0.1)), True, T_match_query, {}, None)

    by_odometry = CrossSessionConfirmation()
    by_odometry.check(first, [truthful(first, keyframes[2])], keyframes)
    (held,) = by_odometry.check(second, [truthful(second, keyframes[16])], keyframes)
    assert not held.accepted and held.failure.gate == "cross_session_confirmations"

    corrected = CrossSessionConfirmation()
    corrected.check(first, [truthful(first, keyframes[2])], keyframes, T_map_match=T_map_match)
    (accepted,) = corrected.check(second, [truthful(second, keyframes[16])], keyframes, T_map_match=T_map_match)
    assert accepted.accepted and accepted.scores["cross_session_agreeing"] == 2.0
