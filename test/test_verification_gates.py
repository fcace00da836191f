"""Shared gates: post-ICP alignment, odometry agreement and the ambiguity of a query's candidates."""

import numpy as np
import pytest
from test_verification_scenes import candidate, keyframe

from salsa_core.config.verification import IcpGatesConfig
from salsa_core.geometry import make_transform, yaw_matrix
from salsa_core.types import LoopDecision
from salsa_core.verification.gates import alignment_failure, ambiguity_check, odometry_failure, per_candidate_odometry, prediction_failure
from salsa_core.verification.icp import AlignmentQuality


def _accepted(match_id, T_match_query):
    return LoopDecision(candidate(0, match_id), True, T_match_query, {"overlap": 0.9})


def test_alignment_gates_fire_in_order_with_value_and_threshold():
    gates = IcpGatesConfig(min_correspondences=100, min_overlap=0.5, max_rmse_m=0.2)
    scores = {}
    assert alignment_failure(AlignmentQuality(0.9, 0.05, 400, 444), gates, scores) is None
    assert scores == {"icp_correspondences": 400.0, "overlap": 0.9, "rmse_m": 0.05}
    few = alignment_failure(AlignmentQuality(0.9, 0.05, 50, 55), gates, {})
    assert (few.gate, few.value, few.threshold) == ("min_correspondences", 50.0, 100.0)
    low = alignment_failure(AlignmentQuality(0.3, 0.05, 300, 1000), gates, {})
    assert (low.gate, low.value, low.threshold) == ("min_overlap", 0.3, 0.5)
    rough = alignment_failure(AlignmentQuality(0.8, 0.25, 800, 1000), gates, {})
    assert (rough.gate, rough.value, rough.threshold) == ("max_rmse_m", 0.25, 0.2)
    scores = {}
    sliding = alignment_failure(AlignmentQuality(0.9, 0.05, 400, 444, translation_constraint=0.003), gates, scores)
    assert (sliding.gate, sliding.value, sliding.threshold) == ("min_translation_constraint", 0.003, 0.02)
    assert scores["translation_constraint"] == 0.003
    assert alignment_failure(AlignmentQuality(0.9, 0.05, 400, 444, translation_constraint=0.003), gates.model_copy(update={"min_translation_constraint": None}), {}) is None


def test_odometry_gate_is_skipped_without_a_prior_or_a_bound():
    T = make_transform(translation=[4.0, 0.0, 0.0])
    assert odometry_failure(T, None, IcpGatesConfig(max_correction_m=1.0), {}) is None
    scores = {}
    assert odometry_failure(T, np.eye(4), IcpGatesConfig(), scores) is None
    assert scores["correction_m"] == pytest.approx(4.0)
    assert per_candidate_odometry(None, 3) == [None, None, None]


def test_far_predictions_are_rejected_before_registration():
    near, far = make_transform(translation=[12.0, 16.0, 0.0]), make_transform(translation=[30.0, 0.0, 0.0])
    scores = {}
    assert prediction_failure(near, IcpGatesConfig(max_predicted_distance_m=25.0), scores) is None
    assert scores == {"predicted_distance_m": pytest.approx(20.0)}
    failure = prediction_failure(far, IcpGatesConfig(max_predicted_distance_m=25.0), {})
    assert (failure.gate, failure.value, failure.threshold) == ("max_predicted_distance_m", 30.0, 25.0)
    assert prediction_failure(far, IcpGatesConfig(max_predicted_distance_m=None), {}) is None
    assert prediction_failure(None, IcpGatesConfig(max_predicted_distance_m=1.0), {}) is None


def test_icp_verifier_skips_registration_of_far_predictions(monkeypatch):
    from salsa_core.verification import icp
    from salsa_core.verification.icp_verifier import IcpVerifier

    prepared = []
    real_prepare = icp.prepare_target
    monkeypatch.setattr(icp, "prepare_target", lambda points, config: prepared.append(len(points)) or real_prepare(points, config))
    points = np.random.default_rng(0).uniform(-20.0, 20.0, (2000, 3))
    query, match = keyframe(1, points), keyframe(0, points)
    decision, = IcpVerifier(gates=IcpGatesConfig(max_predicted_distance_m=25.0)).verify(
        query, [(match, candidate(1, 0))], [make_transform(translation=[40.0, 0.0, 0.0])]
    )
    assert not decision.accepted and decision.failure.gate == "max_predicted_distance_m"
    assert prepared == [], "no candidate reached ICP: the query's KD-tree and normals must not be built"
    IcpVerifier().verify(query, [(match, candidate(1, 0, yaw_rad=0.0))], [np.eye(4)])
    assert prepared == [2000]


def test_consistent_candidates_stay_accepted():
    # two database keyframes 3 m apart along x; both alignments put the query at x = 10
    matches = [keyframe(1, np.zeros((1, 3)), T_odom_sensor=make_transform(translation=[7.0, 0, 0])),
               keyframe(2, np.zeros((1, 3)), T_odom_sensor=make_transform(translation=[10.0, 0, 0]))]
    decisions = [_accepted(1, make_transform(translation=[3.0, 0, 0])), _accepted(2, make_transform(translation=[0.1, 0, 0]))]
    checked = ambiguity_check(decisions, matches, [None, None], IcpGatesConfig(max_ambiguity_m=2.0))
    assert all(d.accepted for d in checked)
    assert checked[0].scores["ambiguity_m"] == pytest.approx(0.1) and checked[0].scores["overlap"] == 0.9


def test_repeated_geometry_rejects_every_accepted_candidate():
    # a corridor of 6 m bays: each candidate aligns "in its own bay", so they disagree by 6 m
    matches = [keyframe(k, np.zeros((1, 3)), T_odom_sensor=make_transform(translation=[6.0 * k, 0, 0])) for k in range(3)]
    decisions = [_accepted(k, np.eye(4)) for k in range(3)]
    decisions[2] = LoopDecision(candidate(0, 2), False, None, {}, None)  # a rejection stays as it is
    checked = ambiguity_check(decisions, matches, [None] * 3, IcpGatesConfig(max_ambiguity_m=2.0))
    assert [d.accepted for d in checked] == [False, False, False]
    for decision in checked[:2]:
        assert decision.failure.gate == "max_ambiguity_m"
        assert decision.failure.value == pytest.approx(6.0) and decision.failure.threshold == 2.0
    assert checked[2] is decisions[2]
    assert all(d.accepted for d in ambiguity_check(decisions, matches, [None] * 3, IcpGatesConfig(max_ambiguity_m=None))[:2])


def test_candidates_with_priors_are_compared_through_their_corrections():
    # priors say the matches are 5 m and 11 m behind; the alignments agree (both off by the same drift)
    priors = [make_transform(translation=[5.0, 0, 0]), make_transform(translation=[11.0, 0, 0])]
    drift = make_transform(yaw_matrix(0.01), [0.8, 0.2, 0.0])
    decisions = [_accepted(1, priors[0] @ drift), _accepted(2, priors[1] @ drift)]
    matches = [keyframe(1, np.zeros((1, 3))), keyframe(2, np.zeros((1, 3)))]  # odometry poses unused with priors
    assert all(d.accepted for d in ambiguity_check(decisions, matches, priors, IcpGatesConfig()))
    aliased = [_accepted(1, priors[0] @ drift), _accepted(2, priors[1] @ make_transform(translation=[-6.0, 0, 0]) @ drift)]
    checked = ambiguity_check(aliased, matches, priors, IcpGatesConfig())
    assert [d.failure.gate for d in checked] == ["max_ambiguity_m"] * 2
    assert checked[0].failure.value == pytest.approx(6.0, abs=0.1)


def test_sessions_are_not_compared_with_each_other():
    other_session = keyframe(5, np.zeros((1, 3)), T_odom_sensor=make_transform(translation=[100.0, 0, 0]))
    other_session.session = 1
    matches = [keyframe(1, np.zeros((1, 3))), other_session]
    decisions = [_accepted(1, np.eye(4)), _accepted(5, np.eye(4))]
    assert all(d.accepted for d in ambiguity_check(decisions, matches, [None, None], IcpGatesConfig()))


@pytest.mark.parametrize("bad", ["nan", "inf", "shape"])
def test_a_prior_that_is_not_a_finite_transform_is_refused_not_skipped(bad):
    """A NaN prior used to pass every odometry gate silently (NaN > threshold is False): the
    predicted-distance and correction gates then accepted whatever ICP found."""
    infinite = np.eye(4)
    infinite[0, 3] = np.inf
    prior = {"nan": np.full((4, 4), np.nan), "inf": infinite, "shape": np.eye(3)}[bad]
    with pytest.raises(ValueError, match=r"T_match_query_odom\[1\].*pass None"):
        per_candidate_odometry([np.eye(4), prior], 2)
    checked = per_candidate_odometry([make_transform(translation=[1.0, 0.0, 0.0]), None], 2)
    assert checked[1] is None and checked[0][0, 3] == 1.0


def test_a_prior_slightly_off_orthonormal_is_taken_as_it_is():
    """A pose graph's prediction from real reference poses is orthonormal only to about 1e-5
    (hku2's made salsa evaluate --verify fail when priors had to pass as_transform)."""
    prior = make_transform(yaw_matrix(0.3), [2.0, 0.0, 0.0])
    prior[:3, :3] *= 1.0 + 2e-5
    (checked,) = per_candidate_odometry([prior], 1)
    np.testing.assert_array_equal(checked, prior)


def test_icp_verifier_refuses_a_nan_prior():
    from salsa_core.verification.icp_verifier import IcpVerifier

    points = np.random.default_rng(0).uniform(-20.0, 20.0, (2000, 3))
    with pytest.raises(ValueError, match="T_match_query_odom"):
        IcpVerifier().verify(keyframe(1, points), [(keyframe(0, points), candidate(1, 0, yaw_rad=0.0))], [np.full((4, 4), np.nan)])


def test_look_alikes_in_a_map_not_joined_yet_refuse_only_their_own_loops():
    """The query's own loop agrees with its odometry (a prior); two loops to a saved map that no loop
    has joined yet place it in two bays 6 m apart: those two are refused, the query's own loop is not.
    Ambiguity among the candidates with priors still refuses the map's loops too."""
    bays = []
    for k in range(2):
        bay = keyframe(10 + k, np.zeros((1, 3)), T_odom_sensor=make_transform(translation=[6.0 * k, 0, 0]))
        bay.session = 1
        bays.append(bay)
    prior = make_transform(translation=[4.0, 0, 0])
    own = keyframe(1, np.zeros((1, 3)))
    decisions = [_accepted(1, prior), _accepted(10, np.eye(4)), _accepted(11, np.eye(4))]
    checked = ambiguity_check(decisions, [own, *bays], [prior, None, None], IcpGatesConfig(max_ambiguity_m=2.0))
    assert [d.accepted for d in checked] == [True, False, False]
    assert checked[0].scores["ambiguity_m"] == 0.0 and checked[1].failure.value == pytest.approx(6.0)

    second_own = keyframe(2, np.zeros((1, 3)))
    aliased = [_accepted(1, prior), _accepted(2, prior @ make_transform(translation=[-6.0, 0, 0])), _accepted(10, np.eye(4))]
    checked = ambiguity_check(aliased, [own, second_own, bays[0]], [prior, prior, None], IcpGatesConfig(max_ambiguity_m=2.0))
    assert [d.accepted for d in checked] == [False, False, False]
