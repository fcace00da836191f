"""SpectralGV: the score formula, ranking of true matches, the implied sensor distance, the
overlap under it and the nearest-first ranking, uniform subsampling, bounded memory."""

import numpy as np
import pytest
from test_verification_scenes import box_scene, keypoint_pairs, planar_pose

from salsa_core.config.verification import SpectralGVConfig
from salsa_core.geometry import make_transform, transform_points, yaw_matrix
from salsa_core.verification.spectral_gv import SpectralGV, SpectralGVResult


def _reference_score(query_points, query_features, candidate_points, candidate_features, d=0.4, iterations=5):
    """Plain float64 SpectralGV straight from the paper, for small inputs."""
    q = query_features / np.linalg.norm(query_features, axis=1, keepdims=True)
    c = candidate_features / np.linalg.norm(candidate_features, axis=1, keepdims=True)
    matched = candidate_points[np.argmax(q @ c.T, axis=1)]
    length_query = np.linalg.norm(query_points[:, None] - query_points[None], axis=2)
    length_match = np.linalg.norm(matched[:, None] - matched[None], axis=2)
    M = np.maximum(0.0, 1.0 - (length_query - length_match) ** 2 / d**2)
    v = np.ones(len(M))
    for _ in range(iterations):
        v = M @ v
        v /= np.linalg.norm(v)
    return v @ M @ v / len(M)


@pytest.fixture(scope="module")
def scene_points():
    return box_scene(np.random.default_rng(0)).astype(np.float32)


@pytest.mark.parametrize("count", [120, 700])  # one row block, several row blocks (the last one partial)
def test_score_matches_the_reference_formula(scene_points, count):
    rng = np.random.default_rng(1)
    pair = keypoint_pairs(scene_points, planar_pose(4.0, 1.0, 2.0), rng, count=count, outlier_fraction=0.5)
    query, match = pair.query, pair.match
    result = SpectralGV(SpectralGVConfig(num_points=1000, candidate_points=1000)).score(
        query.keypoints, query.local_features, [match.keypoints], [match.local_features]
    )
    expected = _reference_score(query.keypoints.astype(np.float64), query.local_features, match.keypoints.astype(np.float64), match.local_features)
    assert result.num_correspondences == count
    assert result.scores[0] == pytest.approx(expected, rel=1e-3)


def test_true_match_ranks_first_among_distractors(scene_points):
    rng = np.random.default_rng(2)
    T_match_query = planar_pose(6.0, -3.0, np.radians(170.0))
    pair = keypoint_pairs(scene_points, T_match_query, rng, count=1500, outlier_fraction=0.6)
    query, match = pair.query, pair.match
    keypoints, features = [match.keypoints], [match.local_features]
    # distractors: same features on scrambled geometry (feature matches without a rigid motion),
    # another place with random features, and a copy whose features are shuffled among points
    keypoints.append(rng.permutation(match.keypoints))
    features.append(match.local_features)
    other = box_scene(rng).astype(np.float32)[:1500]
    keypoints.append(other)
    features.append(rng.normal(size=(1500, 16)).astype(np.float32))
    keypoints.append(match.keypoints)
    features.append(rng.permutation(match.local_features))
    order = rng.permutation(len(keypoints))
    result = SpectralGV().score(query.keypoints, query.local_features, [keypoints[i] for i in order], [features[i] for i in order])
    true_index = int(np.flatnonzero(order == 0)[0])
    assert result.ranking()[0] == true_index
    distractor_best = np.delete(result.scores, true_index).max()
    assert result.scores[true_index] > 3 * distractor_best



@pytest.mark.parametrize("x_m, y_m, yaw_deg", [(6.0, -3.0, 170.0), (0.5, 1.0, -20.0), (14.0, 2.0, 90.0)])
def test_distance_is_that_between_the_two_sensors(scene_points, x_m, y_m, yaw_deg):
    rng = np.random.default_rng(7)
    pair = keypoint_pairs(scene_points, planar_pose(x_m, y_m, np.radians(yaw_deg)), rng, count=1500, outlier_fraction=0.6)
    scrambled = rng.permutation(pair.match.keypoints)
    result = SpectralGV().score(pair.query.keypoints, pair.query.local_features, [pair.match.keypoints, scrambled], [pair.match.local_features] * 2)
    assert result.distances_m[0] == pytest.approx(np.hypot(x_m, y_m), abs=0.1)
    assert np.isfinite(result.distances_m[1])


def motions_at(distances_m):
    """(B, 4, 4) motions translated by each distance along x (m); all NaN where it is inf."""
    motions = np.tile(np.eye(4), (len(distances_m), 1, 1))
    motions[:, 0, 3] = distances_m
    motions[~np.isfinite(distances_m)] = np.nan
    return motions


def test_ranking_puts_the_nearest_of_the_alike_scores_first():
    scores = np.array([0.30, 0.50, 0.47, 0.20, 0.46])
    distances = np.array([1.0, 6.0, 2.0, 0.5, np.inf])
    def ranking(ratio, positions=None, offset_m=10.0):
        return SpectralGVResult(scores, motions_at(distances), np.ones(5), 100, ratio, offset_m).ranking(positions).tolist()
    assert ranking(0.9) == [2, 1, 4, 0, 3]  # 0.47 and 0.46 are within 90% of 0.50; 4 has no distance
    assert ranking(1.0) == [1, 2, 4, 0, 3]  # by score alone
    assert ranking(0.3) == [3, 0, 2, 1, 4]
    # the map guard: candidate 2 lies 60 m from the top-scoring candidate 1 (a look-alike), 3 and 0 near it
    positions = np.array([[4.0, 0.0, 0.0], [0.0, 0.0, 0.0], [60.0, 0.0, 0.0], [0.0, 3.0, 0.0], [1.0, 1.0, 0.0]])
    assert ranking(0.9, positions) == [1, 4, 2, 0, 3]
    assert ranking(0.3, positions) == [3, 0, 1, 4, 2]
    assert ranking(0.3, positions, offset_m=None) == ranking(0.3)
    assert SpectralGVResult(np.zeros(3), motions_at(distances[:3]), np.ones(3), 0, 0.9, 10.0).ranking().tolist() == [0, 1, 2]
    assert SpectralGVResult(np.zeros(0), np.zeros((0, 4, 4)), np.zeros(0), 0, 0.9, 10.0).ranking().tolist() == []


def test_ranking_weighs_each_score_by_its_overlap():
    scores = np.array([0.50, 0.30, 0.40])
    overlaps = np.array([0.3, 0.9, 0.2])
    result = SpectralGVResult(scores, motions_at(np.array([1.0, 2.0, 3.0])), overlaps, 100, 1.0, None)
    np.testing.assert_allclose(result.ranking_scores, [0.15, 0.27, 0.08])
    assert result.ranking().tolist() == [1, 0, 2]


def test_a_look_alike_that_does_not_overlap_the_query_ranks_below_the_place(scene_points):
    """The look-alike shares 60% of the query's keypoints (right features, one rigid motion) and
    carries as many again that lie elsewhere; the scan of the place overlaps the query wholly
    but only 35% of its features are right. The look-alike scores higher, the place ranks first."""
    rng = np.random.default_rng(9)
    query_points = scene_points[rng.choice(len(scene_points), size=1500, replace=False)]
    query_features = rng.normal(size=(1500, 16)).astype(np.float32)
    T_place_query, T_alike_query = planar_pose(2.0, 1.0, 0.3), planar_pose(-3.0, 4.0, -1.0)
    place_features = np.where((rng.random(1500) < 0.35)[:, None], query_features, rng.normal(size=(1500, 16))).astype(np.float32)
    shared = rng.random(1500) < 0.6
    elsewhere = scene_points[rng.choice(len(scene_points), size=int(shared.sum()), replace=False)] + np.array([200.0, 0.0, 0.0], np.float32)
    alike_points = np.vstack([transform_points(T_alike_query, query_points[shared]), elsewhere]).astype(np.float32)
    alike_features = np.vstack([query_features[shared], rng.normal(size=(len(elsewhere), 16))]).astype(np.float32)
    candidates = [transform_points(T_place_query, query_points).astype(np.float32), alike_points]
    features = [place_features, alike_features]
    by_ranking_score = SpectralGVConfig(nearest_score_ratio=1.0)  # no nearest-first group: the overlap alone reorders
    result = SpectralGV(by_ranking_score).score(query_points, query_features, candidates, features)
    assert result.scores[1] > result.scores[0]
    assert result.overlaps[0] > 0.95 and result.overlaps[1] == pytest.approx(0.5, abs=0.05)
    assert result.ranking().tolist() == [0, 1]
    by_score = SpectralGV(by_ranking_score.model_copy(update={"overlap_radius_m": None})).score(query_points, query_features, candidates, features)
    np.testing.assert_array_equal(by_score.scores, result.scores)
    assert by_score.overlaps.tolist() == [1.0, 1.0] and by_score.ranking().tolist() == [1, 0]


def test_the_overlap_of_a_subsample_estimates_that_of_all_keypoints_and_leaves_the_scores(scene_points):
    """The candidate lies half on the query's scan and half 200 m away: its overlap is 0.5,
    measured on all 3000 keypoints or on 300 of them, and the scores do not depend on how many."""
    rng = np.random.default_rng(4)
    query_points = scene_points[rng.choice(len(scene_points), size=1500, replace=False)]
    query_features = rng.normal(size=(1500, 16)).astype(np.float32)
    T_candidate_query = planar_pose(1.0, -2.0, 0.5)
    elsewhere = scene_points[rng.choice(len(scene_points), size=1500, replace=False)] + np.array([200.0, 0.0, 0.0], np.float32)
    candidate = np.vstack([transform_points(T_candidate_query, query_points), elsewhere]).astype(np.float32)
    candidate_features = np.vstack([query_features, rng.normal(size=(1500, 16))]).astype(np.float32)
    everything = SpectralGV(SpectralGVConfig(overlap_points=3000)).score(query_points, query_features, [candidate], [candidate_features])
    sample = SpectralGV(SpectralGVConfig(overlap_points=300)).score(query_points, query_features, [candidate], [candidate_features])
    assert everything.overlaps[0] == pytest.approx(0.5, abs=0.01)
    assert sample.overlaps[0] == pytest.approx(0.5, abs=0.1) and sample.overlaps[0] != everything.overlaps[0]
    np.testing.assert_array_equal(sample.scores, everything.scores)
    np.testing.assert_array_equal(sample.distances_m, everything.distances_m)


def test_the_nearer_scan_of_one_place_ranks_first(scene_points):
    """Two scans of the query's place, 1 m and 7 m away, score alike; the nearer comes first
    unless the ranking is by score alone."""
    rng = np.random.default_rng(8)
    far = keypoint_pairs(scene_points, planar_pose(7.0, 0.0, 0.2), rng, count=1500, outlier_fraction=0.5)
    T_near_query = planar_pose(1.0, 0.0, 0.1)
    near = transform_points(T_near_query @ np.linalg.inv(planar_pose(7.0, 0.0, 0.2)), far.match.keypoints).astype(np.float32)
    query = far.query
    near_features = far.match.local_features.copy()
    near_features[rng.random(len(near_features)) < 0.03] = rng.normal(size=16)  # a few features lost: a slightly lower score
    features = [far.match.local_features, near_features]
    by_distance = SpectralGV(SpectralGVConfig(nearest_score_ratio=0.9)).score(query.keypoints, query.local_features, [far.match.keypoints, near], features)
    by_score = SpectralGV(SpectralGVConfig(nearest_score_ratio=1.0)).score(query.keypoints, query.local_features, [far.match.keypoints, near], features)
    np.testing.assert_allclose(by_distance.distances_m, [7.0, 1.0], atol=0.1)
    assert 0.9 * by_distance.scores[0] <= by_distance.scores[1] < by_distance.scores[0]
    assert by_distance.ranking().tolist() == [1, 0]
    assert by_score.ranking().tolist() == [0, 1]

def test_score_is_invariant_to_the_candidate_frame(scene_points):
    rng = np.random.default_rng(3)
    pair = keypoint_pairs(scene_points, planar_pose(2.0, 2.0, 0.5), rng, count=800, outlier_fraction=0.5)
    query, match = pair.query, pair.match
    moved = transform_points(make_transform(yaw_matrix(2.5), [30.0, -7.0, 1.0]), match.keypoints).astype(np.float32)
    sgv = SpectralGV()
    scores = sgv.score(query.keypoints, query.local_features, [match.keypoints, moved], [match.local_features] * 2).scores
    assert scores[0] > 0.05
    assert scores[1] == pytest.approx(scores[0], rel=1e-3)


def test_subsampling_is_uniform_not_truncation_by_order(scene_points):
    """Keypoints sorted so that the first half are all outliers: truncation would score ~0."""
    rng = np.random.default_rng(4)
    pair = keypoint_pairs(scene_points, planar_pose(0.0, 5.0, 1.0), rng, count=3000, outlier_fraction=0.0)
    query, match = pair.query, pair.match
    features = query.local_features.copy()
    features[:1500] = rng.normal(size=(1500, 16))  # the first half by order: outliers
    config = SpectralGVConfig(num_points=500, candidate_points=3000)
    result = SpectralGV(config).score(query.keypoints, features, [match.keypoints], [match.local_features])
    truncated = SpectralGV(config).score(query.keypoints[:500], features[:500], [match.keypoints], [match.local_features])
    assert result.num_correspondences == 500
    assert result.scores[0] > 5 * truncated.scores[0]


def test_batching_does_not_change_scores(scene_points):
    rng = np.random.default_rng(5)
    pairs = [keypoint_pairs(scene_points, planar_pose(k, 0.0, 0.3 * k), rng, count=600, outlier_fraction=0.2 * k) for k in range(5)]
    keypoints = [pair.match.keypoints for pair in pairs]
    features = [pair.match.local_features for pair in pairs]
    query = pairs[0].query
    one = SpectralGV(SpectralGVConfig(batch_size=1)).score(query.keypoints, query.local_features, keypoints, features)
    five = SpectralGV(SpectralGVConfig(batch_size=5)).score(query.keypoints, query.local_features, keypoints, features)
    np.testing.assert_allclose(one.scores, five.scores, rtol=1e-5)
    assert one.scores[0] == one.scores.max()


@pytest.mark.parametrize("distinct", [1, 2, 5])
def test_a_candidate_whose_keypoints_lie_on_one_line_has_no_motion(scene_points, distinct):
    """Few distinct candidate keypoints on one line (every query keypoint matched to one of them):
    the rotation about the line is undetermined, so there is no motion, distance or overlap."""
    rng = np.random.default_rng(8)
    pair = keypoint_pairs(scene_points, planar_pose(3.0, 1.0, 0.5), rng, count=300)
    line = np.zeros((distinct, 3), np.float32)
    line[:, 0] = np.arange(distinct) * 2.0
    features = pair.match.local_features[:distinct]
    result = SpectralGV().score(pair.query.keypoints, pair.query.local_features, [line, pair.match.keypoints], [features, pair.match.local_features])
    assert result.scores[0] > 0.0  # it is scored: its duplicated correspondences agree with one another
    assert np.isnan(result.motions[0]).all() and result.distances_m[0] == np.inf and result.overlaps[0] == 0.0
    assert np.isfinite(result.motions[1]).all() and result.overlaps[1] > 0.5


@pytest.mark.parametrize("distinct", [3, 5, 20])
def test_float32_keypoints_on_a_slanted_line_have_no_motion(scene_points, distinct):
    """Keypoints of one line along no axis, given (as always) in float32: their rounding puts them
    about 1e-7 of their magnitude off the line, which must not count as spanning a plane."""
    rng = np.random.default_rng(8)
    pair = keypoint_pairs(scene_points, planar_pose(3.0, 1.0, 0.5), rng, count=300)
    line = (np.array([3.3, -7.1, 1.2]) + np.arange(distinct)[:, None] * 2.0 * np.array([0.8, 0.5, 0.1])).astype(np.float32)
    features = pair.match.local_features[:distinct]
    result = SpectralGV().score(pair.query.keypoints, pair.query.local_features, [line, pair.match.keypoints], [features, pair.match.local_features])
    assert result.scores[0] > 0.0
    assert np.isnan(result.motions[0]).all() and result.distances_m[0] == np.inf and result.overlaps[0] == 0.0
    assert np.isfinite(result.motions[1]).all() and result.overlaps[1] > 0.5


def test_empty_inputs_score_zero(scene_points):
    rng = np.random.default_rng(6)
    pair = keypoint_pairs(scene_points, planar_pose(0.0, 0.0, 0.0), rng, count=200)
    sgv = SpectralGV()
    result = sgv.score(pair.query.keypoints, pair.query.local_features,
                       [np.zeros((0, 3), np.float32), pair.match.keypoints], [np.zeros((0, 16), np.float32), pair.match.local_features])
    assert result.scores[0] == 0.0 and result.scores[1] > 0.0
    nothing = sgv.score(np.zeros((0, 3), np.float32), np.zeros((0, 16), np.float32), [pair.match.keypoints], [pair.match.local_features])
    assert nothing.num_correspondences == 0 and nothing.scores.tolist() == [0.0]
    with pytest.raises(ValueError, match="candidate keypoint sets"):
        sgv.score(pair.query.keypoints, pair.query.local_features, [pair.match.keypoints], [])


def test_a_candidate_scores_alike_alone_and_after_other_candidates(scene_points):
    """Each candidate's subsamples (its ``candidate_points`` keypoints, and the ``overlap_points``
    the overlap is measured on) are its own: its score, motion and overlap do not depend on which
    candidates precede it in the call (e.g. one left out by an odometry gate, or scored through the
    other query view). The place has 3000 keypoints of the query's scene and 1000 lying 200 m away
    (overlap 0.75), the candidate ahead of it 4000: both are above candidate_points (3000) and
    overlap_points (500), so every subsample is drawn."""
    rng = np.random.default_rng(10)
    pair = keypoint_pairs(scene_points, planar_pose(3.0, -1.0, 0.4), rng, count=3000, outlier_fraction=0.5)
    query = pair.query
    elsewhere = scene_points[rng.choice(len(scene_points), size=1000, replace=False)] + np.array([200.0, 0.0, 0.0], np.float32)
    place_points = np.vstack([pair.match.keypoints, elsewhere]).astype(np.float32)
    place_features = np.vstack([pair.match.local_features, rng.normal(size=(1000, 16))]).astype(np.float32)
    ahead = keypoint_pairs(scene_points, planar_pose(-5.0, 2.0, -0.8), rng, count=4000, outlier_fraction=0.5).match
    sgv = SpectralGV()
    alone = sgv.score(query.keypoints, query.local_features, [place_points], [place_features])
    behind = sgv.score(query.keypoints, query.local_features, [ahead.keypoints, place_points], [ahead.local_features, place_features])
    assert np.isfinite(behind.motions[0]).all() and alone.overlaps[0] == pytest.approx(0.75, abs=0.1)
    assert behind.scores[1] == alone.scores[0]
    assert behind.overlaps[1] == alone.overlaps[0]
    np.testing.assert_array_equal(behind.motions[1], alone.motions[0])
