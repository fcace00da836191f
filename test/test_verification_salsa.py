"""SalsaVerifier: SpectralGV re-ranking -> RANSAC -> ICP -> gates on synthetic keyframes."""

import numpy as np
import pytest
from test_verification_scenes import box_scene, candidate, keyframe, keypoint_pairs, observe, planar_pose

from salsa_core.config import PipelineConfig
from salsa_core.config.verification import IcpGatesConfig, SalsaGatesConfig, SpectralGVConfig
from salsa_core.descriptor.salsa_descriptor import SalsaDescriptor
from salsa_core.factories import make_verifier
from salsa_core.geometry import invert_transform, make_transform, rotation_angle, transform_points
from salsa_core.types import DescriptorMatch
from salsa_core.verification.base import Verifier
from salsa_core.verification.loop_acceptance import limit_accepted
from salsa_core.verification.salsa_verifier import SalsaVerifier, match_keypoints


def _pose_error(T_estimate, T_true):
    delta = invert_transform(T_true) @ T_estimate
    return np.linalg.norm(delta[:3, 3]), np.degrees(rotation_angle(delta))


@pytest.fixture(scope="module")
def world():
    return box_scene(np.random.default_rng(0))


def _revisit(world, rng, yaw_deg, offset_m, outlier_fraction, outliers="random"):
    """Match keyframe at the origin, query keyframe offset_m away turned by yaw_deg (see
    keypoint_pairs for the two kinds of outlier features)."""
    heading = rng.uniform(0.0, 2.0 * np.pi)
    T_world_query = planar_pose(offset_m * np.cos(heading), offset_m * np.sin(heading), np.radians(yaw_deg))
    match_points = observe(world, np.eye(4), rng)
    query_points = observe(world, T_world_query, rng)
    pair = keypoint_pairs(match_points, T_world_query, rng, outlier_fraction=outlier_fraction, outliers=outliers)
    return keyframe(50, query_points, pair.query), keyframe(3, match_points, pair.match), T_world_query


@pytest.mark.parametrize("outlier_fraction", [0.3, 0.5, 0.7])
@pytest.mark.parametrize("yaw_deg, offset_m", [(180.0, 10.0), (-100.0, 6.0), (20.0, 2.0)])
def test_ransac_and_icp_recover_the_pose(world, outlier_fraction, yaw_deg, offset_m):
    """The mutual correspondences RANSAC sees hold ``outlier_fraction`` wrong pairs (swapped
    features survive mutual matching); ICP then refines on the keyframes' points."""
    rng = np.random.default_rng(abs(int(yaw_deg)) + int(100 * outlier_fraction))
    query, match, T_match_query = _revisit(world, rng, yaw_deg, offset_m, outlier_fraction, outliers="swapped")
    verifier = SalsaVerifier()
    assert isinstance(verifier, Verifier)
    (decision,) = verifier.verify(query, [(match, candidate(50, 3))])
    assert decision.accepted, decision.reason
    translation_m, rotation_deg = _pose_error(decision.T_match_query, T_match_query)
    assert translation_m < 0.1 and rotation_deg < 0.5
    assert decision.scores["inlier_ratio"] == pytest.approx(1.0 - outlier_fraction, abs=0.05)
    assert decision.scores["sgv_distance_m"] == pytest.approx(offset_m, abs=0.2)  # what SpectralGV's ranking reads
    for key in ("sgv_score", "inliers", "inlier_ratio", "overlap", "rmse_m", "icp_correspondences"):
        assert key in decision.scores


@pytest.mark.parametrize("seed", [12, 13, 14])
def test_icp_refines_the_ransac_pose(world, seed):
    """Few noisy keypoints (200, 0.25 m noise, half of them wrong pairs) leave RANSAC centimetres
    and tenths of a degree off; ICP on the keyframes' points brings the pose closer."""
    rng = np.random.default_rng(seed)
    heading = rng.uniform(0.0, 2.0 * np.pi)
    T_match_query = planar_pose(8.0 * np.cos(heading), 8.0 * np.sin(heading), np.radians(170.0))
    match_points = observe(world, np.eye(4), rng)
    pair = keypoint_pairs(match_points, T_match_query, rng, count=200, outlier_fraction=0.5, noise_m=0.25, outliers="swapped")
    query, match = keyframe(50, observe(world, T_match_query, rng), pair.query), keyframe(3, match_points, pair.match)
    verifier = SalsaVerifier()
    ransac = match_keypoints(pair.query, pair.match, verifier.ransac)
    (decision,) = verifier.verify(query, [(match, candidate(50, 3))])
    assert decision.accepted, decision.reason
    ransac_m, ransac_deg = _pose_error(ransac.T_target_source, T_match_query)
    refined_m, refined_deg = _pose_error(decision.T_match_query, T_match_query)
    assert refined_m < 0.1 and refined_deg < 0.5
    assert refined_m < ransac_m and refined_deg < ransac_deg


def test_true_match_is_re_ranked_first_and_distractors_are_rejected(world):
    rng = np.random.default_rng(7)
    query, match, T_match_query = _revisit(world, rng, 150.0, 5.0, 0.5)
    elsewhere_world = box_scene(rng)
    distractors = []
    for k in range(4):
        points = observe(elsewhere_world, planar_pose(8.0 * k, 0.0, 0.0), rng)
        features = rng.permutation(match.descriptor.local_features)  # feature-alike, geometry-unlike
        descriptor = SalsaDescriptor(np.zeros(256, np.float32), points[: len(features)], features)
        distractors.append(keyframe(10 + k, points, descriptor))
    pairs = [(d, candidate(50, d.id, rank=r)) for r, d in enumerate(distractors)] + [(match, candidate(50, 3, rank=4))]
    decisions = SalsaVerifier().verify(query, pairs)
    assert len(decisions) == 5
    assert decisions[0].candidate.match_id == 3 and decisions[0].accepted
    assert [d.scores["sgv_rank"] for d in decisions] == [0.0, 1.0, 2.0, 3.0, 4.0]
    for rejected in decisions[1:]:
        assert not rejected.accepted
        # RANSAC's gates refuse a distractor, or ICP from SpectralGV's motion (icp_when_ransac_fails) finds no overlap
        assert rejected.failure.gate in {"max_pose_candidates", "min_overlap", "max_rmse_m", "min_correspondences"}
        assert rejected.failure.value is not None and rejected.failure.threshold is not None



@pytest.mark.parametrize("offset_m, first", [(10.0, 3), (None, 7)])
def test_a_nearer_look_alike_elsewhere_on_the_map_does_not_jump_the_ranking(world, offset_m, first):
    """A look-alike that SpectralGV puts 1 m from the query (the true match: 5 m) but whose
    keyframe lies 60 m away on the map stays behind the true match unless the guard is off."""
    rng = np.random.default_rng(9)
    query, match, T_world_query = _revisit(world, rng, 30.0, 5.0, 0.5)
    T_near_query = planar_pose(1.0, 0.0, 0.0)
    moved = transform_points(T_near_query @ invert_transform(T_world_query), match.descriptor.keypoints).astype(np.float32)
    features = match.descriptor.local_features.copy()
    features[rng.random(len(features)) < 0.03] = rng.normal(size=features.shape[1])  # a slightly lower score
    look_alike = keyframe(7, match.points, SalsaDescriptor(np.zeros(256, np.float32), moved, features), T_odom_sensor=planar_pose(60.0, 0.0, 0.0))
    verifier = SalsaVerifier(spectral_gv=SpectralGVConfig(nearest_max_offset_m=offset_m))
    decisions = verifier.verify(query, [(match, candidate(50, 3, rank=0)), (look_alike, candidate(50, 7, rank=1))])
    by_id = {d.candidate.match_id: d.scores for d in decisions}
    assert 0.9 * by_id[3]["sgv_score"] <= by_id[7]["sgv_score"] < by_id[3]["sgv_score"]
    assert by_id[7]["sgv_distance_m"] == pytest.approx(1.0, abs=0.2) and by_id[3]["sgv_distance_m"] == pytest.approx(5.0, abs=0.2)
    assert decisions[0].candidate.match_id == first

def test_every_gate_records_value_and_threshold(world):
    rng = np.random.default_rng(8)
    query, match, T_match_query = _revisit(world, rng, 60.0, 4.0, 0.5)
    pair = [(match, candidate(50, 3))]
    strict_sgv = SalsaVerifier(gates=SalsaGatesConfig(min_sgv_score=1e6)).verify(query, pair)[0]
    assert strict_sgv.failure.gate == "min_sgv_score" and strict_sgv.failure.value == strict_sgv.scores["sgv_score"]
    strict_inliers = SalsaVerifier(gates=SalsaGatesConfig(min_inliers=100000, icp_when_ransac_fails=False)).verify(query, pair)[0]
    assert strict_inliers.failure.gate == "min_inliers" and strict_inliers.failure.threshold == 100000
    assert strict_inliers.failure.value == strict_inliers.scores["inliers"]
    strict_ratio = SalsaVerifier(gates=SalsaGatesConfig(min_inlier_ratio=0.99, icp_when_ransac_fails=False)).verify(query, pair)[0]
    assert strict_ratio.failure.gate == "min_inlier_ratio"
    strict_rmse = SalsaVerifier(icp_gates=IcpGatesConfig(max_rmse_m=0.001)).verify(query, pair)[0]
    assert strict_rmse.failure.gate == "max_rmse_m" and strict_rmse.failure.value == strict_rmse.scores["rmse_m"]
    assert strict_rmse.T_match_query is not None  # the pose was estimated, only the gate refused it


def test_odometry_agreement_gate_on_the_salsa_path(world):
    rng = np.random.default_rng(9)
    query, match, T_match_query = _revisit(world, rng, -30.0, 3.0, 0.4)
    pair = [(match, candidate(50, 3))]
    verifier = SalsaVerifier(icp_gates=IcpGatesConfig(max_correction_m=1.0))
    assert verifier.verify(query, pair, [T_match_query])[0].accepted
    drifted = make_transform(translation=[0.0, 3.0, 0.0]) @ T_match_query
    (decision,) = verifier.verify(query, pair, [drifted])
    assert decision.failure.gate == "max_correction_m" and decision.failure.value == pytest.approx(3.0, abs=0.1)


def test_every_agreeing_candidate_is_accepted_and_the_limit_is_the_callers(world):
    rng = np.random.default_rng(10)
    query, match, _ = _revisit(world, rng, 10.0, 1.0, 0.3)
    twin = keyframe(4, match.points, match.descriptor)
    pairs = [(match, candidate(50, 3, rank=0)), (twin, candidate(50, 4, rank=1))]
    decisions = SalsaVerifier().verify(query, pairs)
    assert all(d.accepted for d in decisions)
    limited = limit_accepted(decisions, 1)
    assert [d.accepted for d in limited] == [True, False]
    assert limited[1].failure.gate == "max_accepted" and limited[1].failure.threshold == 1.0
    assert all(d.accepted for d in limit_accepted(decisions, 2))


def test_non_salsa_descriptor_is_a_clear_error(world):
    class Other:
        retrieval_key = np.zeros(4, np.float32)
        query_keys = np.zeros((1, 4), np.float32)

        def for_storage(self):
            return self

        def compare(self, other):
            return DescriptorMatch(0.0)

    rng = np.random.default_rng(11)
    query, match, _ = _revisit(world, rng, 0.0, 1.0, 0.3)
    other = keyframe(5, match.points, Other())
    with pytest.raises(TypeError, match="not a SalsaDescriptor"):
        SalsaVerifier().verify(query, [(other, candidate(50, 5))])
    assert SalsaVerifier().verify(query, []) == []


def test_the_pipeline_builds_the_salsa_verifier_for_the_salsa_descriptor():
    config = PipelineConfig(descriptor="salsa", salsa_gates=SalsaGatesConfig(min_inliers=77), icp_gates=IcpGatesConfig(max_correction_m=4.0))
    verifier = make_verifier(config)
    assert isinstance(verifier, SalsaVerifier)
    assert verifier.gates.min_inliers == 77 and verifier.icp_gates.max_correction_m == 4.0
    assert verifier.spectral_gv.config == config.spectral_gv and verifier.ransac == config.ransac and verifier.icp == config.icp


def test_a_candidate_is_verified_through_the_query_view_it_was_retrieved_through(world):
    """The query's local features as seen match nothing (random); its view turned by pi holds
    the true ones. A candidate retrieved through that view (match yaw pi) is scored and aligned
    with it and accepted; the same candidate retrieved as seen is not."""
    from salsa_core.descriptor.salsa_descriptor import SalsaView

    rng = np.random.default_rng(21)
    query, match, T_match_query = _revisit(world, rng, 180.0, 4.0, 0.3)
    true_view = query.descriptor
    as_seen = SalsaDescriptor(
        true_view.global_descriptor, true_view.keypoints, rng.normal(size=true_view.local_features.shape).astype(np.float32),
        turned=(SalsaView(np.pi, true_view.global_descriptor, true_view.keypoints, true_view.local_features),),
    )
    query = keyframe(query.id, query.points, as_seen)
    (through_turned,) = SalsaVerifier().verify(query, [(match, candidate(50, 3, yaw_rad=np.pi))])
    assert through_turned.accepted, through_turned.reason
    translation_m, rotation_deg = _pose_error(through_turned.T_match_query, T_match_query)
    assert translation_m < 0.1 and rotation_deg < 0.5
    (through_seen,) = SalsaVerifier().verify(query, [(match, candidate(50, 3, yaw_rad=0.0))])
    assert not through_seen.accepted
    assert through_seen.scores["sgv_score"] < through_turned.scores["sgv_score"]


def test_icp_from_the_view_yaw_takes_over_where_ransac_fails_and_the_icp_gates_still_decide(world):
    """Local features that match nothing (every query feature random): RANSAC fails its gates.
    With ``icp_when_ransac_fails`` ICP from the retrieval view's yaw aligns the same place, and
    refuses another place by the ICP gates."""
    rng = np.random.default_rng(21)
    query, match, T_match_query = _revisit(world, rng, 15.0, 2.0, 1.0)
    pair = [(match, candidate(50, 3, yaw_rad=0.0))]
    (refused,) = SalsaVerifier(gates=SalsaGatesConfig(icp_when_ransac_fails=False)).verify(query, pair)
    assert refused.failure.gate in ("min_inliers", "min_inlier_ratio")
    fallback = SalsaVerifier(gates=SalsaGatesConfig(icp_when_ransac_fails=True, icp_seed_when_ransac_fails="view_yaw"))
    (decision,) = fallback.verify(query, pair)
    assert decision.accepted, decision.reason
    translation_m, rotation_deg = _pose_error(decision.T_match_query, T_match_query)
    assert translation_m < 0.1 and rotation_deg < 0.5
    assert decision.scores["icp_from_yaw"] == 1.0 and "inliers" in decision.scores and "overlap" in decision.scores

    elsewhere = box_scene(np.random.default_rng(99))
    other = keyframe(7, observe(elsewhere, np.eye(4), rng), match.descriptor)
    (wrong_place,) = fallback.verify(query, [(other, candidate(50, 7, yaw_rad=0.0))])
    assert not wrong_place.accepted and wrong_place.failure.gate in ("min_overlap", "max_rmse_m", "min_correspondences")


def test_icp_from_spectral_gvs_motion_aligns_a_turned_revisit_that_icp_from_the_view_yaw_cannot(world):
    """RANSAC refused by its gate (``min_inliers`` above any keypoint count): ICP from the view's
    yaw starts 120 deg and 8 m off and does not find the place; ICP from the rigid motion of
    SpectralGV's consistent correspondences does, to the RANSAC path's accuracy."""
    rng = np.random.default_rng(31)
    query, match, T_match_query = _revisit(world, rng, 120.0, 8.0, 0.5, outliers="swapped")
    pair = [(match, candidate(50, 3, yaw_rad=0.0))]
    def verify(seed):
        gates = SalsaGatesConfig(min_inliers=1_000_000, icp_when_ransac_fails=True, icp_seed_when_ransac_fails=seed)
        (decision,) = SalsaVerifier(gates=gates).verify(query, pair)
        return decision
    from_yaw, from_sgv = verify("view_yaw"), verify("spectral_gv")
    assert from_sgv.accepted, from_sgv.reason
    translation_m, rotation_deg = _pose_error(from_sgv.T_match_query, T_match_query)
    assert translation_m < 0.1 and rotation_deg < 0.5
    assert from_sgv.scores["icp_from_sgv"] == 1.0 and "icp_from_yaw" not in from_sgv.scores
    assert from_yaw.scores["icp_from_yaw"] == 1.0
    assert not from_yaw.accepted or _pose_error(from_yaw.T_match_query, T_match_query)[0] > 1.0


def test_the_fallback_from_both_seeds_keeps_whichever_aligns(world):
    """``icp_seed_when_ransac_fails: both``: ICP from SpectralGV's motion and from the view's yaw,
    the larger overlap gated. Where the yaw is 120 deg off, SpectralGV's motion aligns; where
    SpectralGV's motion is 20 m off (the candidate's keypoints shifted from its points), the yaw does."""
    gates = SalsaGatesConfig(min_inliers=1_000_000, icp_seed_when_ransac_fails="both")
    rng = np.random.default_rng(31)
    query, match, T_match_query = _revisit(world, rng, 120.0, 8.0, 0.5, outliers="swapped")
    (turned,) = SalsaVerifier(gates=gates).verify(query, [(match, candidate(50, 3, yaw_rad=0.0))])
    assert turned.accepted and turned.scores["icp_from_sgv"] == 1.0 and "icp_from_yaw" not in turned.scores, turned.reason
    assert _pose_error(turned.T_match_query, T_match_query)[0] < 0.1
    rng = np.random.default_rng(23)
    query, match, T_match_query = _revisit(world, rng, 10.0, 2.0, 0.0)
    shifted = SalsaDescriptor(match.descriptor.global_descriptor, match.descriptor.keypoints + np.float32([20.0, 0.0, 0.0]), match.descriptor.local_features)
    (near,) = SalsaVerifier(gates=gates).verify(query, [(keyframe(3, match.points, shifted), candidate(50, 3, yaw_rad=0.0))])
    assert near.scores["sgv_distance_m"] > 15.0  # SpectralGV's motion is far off
    assert near.accepted and near.scores["icp_from_yaw"] == 1.0 and "icp_from_sgv" not in near.scores, near.reason
    assert _pose_error(near.T_match_query, T_match_query)[0] < 0.1


def test_without_a_spectral_gv_motion_the_fallback_icp_starts_from_the_view_yaw(world):
    """A candidate without keypoints: SpectralGV has no motion and RANSAC fails, so the default
    fallback aligns it by ICP from the view's yaw on the keyframes' points."""
    rng = np.random.default_rng(21)
    query, match, T_match_query = _revisit(world, rng, 15.0, 2.0, 0.0)
    bare = SalsaDescriptor(match.descriptor.global_descriptor, match.descriptor.keypoints[:0], match.descriptor.local_features[:0])
    (decision,) = SalsaVerifier().verify(query, [(keyframe(3, match.points, bare), candidate(50, 3, yaw_rad=0.0))])
    assert "sgv_distance_m" not in decision.scores  # no motion
    assert decision.scores["icp_from_yaw"] == 1.0 and "icp_from_sgv" not in decision.scores
    assert decision.accepted, decision.reason
    translation_m, rotation_deg = _pose_error(decision.T_match_query, T_match_query)
    assert translation_m < 0.1 and rotation_deg < 0.5


def test_a_candidate_with_collinear_keypoints_falls_back_to_icp_from_the_view_yaw(world):
    """Two candidate keypoints, each matched by many query keypoints: SpectralGV's Kabsch motion of
    them would be arbitrary about their line, so it gives none and ICP starts from the view's yaw."""
    rng = np.random.default_rng(22)
    query, match, T_match_query = _revisit(world, rng, 15.0, 2.0, 0.0)
    two = SalsaDescriptor(match.descriptor.global_descriptor, match.descriptor.keypoints[:2], match.descriptor.local_features[:2])
    (decision,) = SalsaVerifier().verify(query, [(keyframe(3, match.points, two), candidate(50, 3, yaw_rad=0.0))])
    assert "sgv_distance_m" not in decision.scores and decision.scores["sgv_score"] > 0.0
    assert decision.scores["icp_from_yaw"] == 1.0 and "icp_from_sgv" not in decision.scores
    assert decision.accepted, decision.reason
    translation_m, rotation_deg = _pose_error(decision.T_match_query, T_match_query)
    assert translation_m < 0.1 and rotation_deg < 0.5


def test_a_candidate_the_odometry_places_too_far_takes_no_place_in_the_ranking(world):
    """A look-alike as good as the true match (here its copy) but predicted 100 m away is refused
    before SpectralGV: with one pose candidate (``max_pose_candidates: 1``) the true match listed
    after it is still the one verified, and the look-alike comes last, unscored."""
    rng = np.random.default_rng(11)
    query, match, T_match_query = _revisit(world, rng, 40.0, 4.0, 0.5)
    look_alike = keyframe(7, match.points, match.descriptor, T_odom_sensor=planar_pose(100.0, 0.0, 0.0))
    verifier = SalsaVerifier(gates=SalsaGatesConfig(max_pose_candidates=1))
    far = planar_pose(100.0, 0.0, 0.0)
    decisions = verifier.verify(query, [(look_alike, candidate(50, 7, rank=0)), (match, candidate(50, 3, rank=1))], [far, T_match_query])
    assert [d.candidate.match_id for d in decisions] == [3, 7]
    assert decisions[0].accepted, decisions[0].reason
    assert decisions[0].scores["sgv_rank"] == 0.0
    refused = decisions[1]
    assert refused.failure.gate == "max_predicted_distance_m" and refused.failure.value == pytest.approx(100.0)
    assert "sgv_score" not in refused.scores
