"""Positives/negatives from poses and partial hard negative mining."""

import numpy as np
import pytest

from salsa_core.config.train import TripletConfig
from salsa_core.geometry import make_transform
from salsa_core.train.datasets import ArraySequence, DatasetError, TrainingSet, interpolate_poses
from salsa_core.train.mining import SubsetPlan, closest_valid, mine_triplets, plan_subset
from salsa_core.train.triplets import build_triplet_index


def _line_sequence(name, place, xs, stamps=None):
    poses = np.stack([make_transform(translation=[x, 0.0, 0.0]) for x in xs])
    stamps = np.arange(len(xs), dtype=float) if stamps is None else np.asarray(stamps, dtype=float)
    clouds = [np.full((5, 3), x, dtype=np.float32) for x in xs]
    return ArraySequence(name, place, clouds, poses, stamps)


def test_positives_within_radius_same_place_only():
    a = _line_sequence("a", "world", [0.0, 1.0, 5.0, 30.0])
    b = _line_sequence("b", "world", [0.5])
    c = _line_sequence("c", "elsewhere", [0.0])
    index = build_triplet_index(TrainingSet([a, b, c]), TripletConfig(positive_radius_m=2.0, negative_radius_m=10.0))
    assert index.positives[0].tolist() == [1, 4]  # a[1] and b[0]; never itself, never place "elsewhere"
    assert index.positives[3].size == 0 and index.positives[5].size == 0
    assert index.queries.tolist() == [0, 1, 4]
    mask = index.negative_mask(np.array([0]), np.arange(6))
    # a[0] vs: itself, a[1] (1 m), a[2] (5 m, in between), a[3] (30 m), b[0], c[0] (other place)
    assert mask[0].tolist() == [False, False, False, True, False, True]


def test_time_gaps_apply_within_a_sequence():
    a = _line_sequence("a", "w", [0.0, 0.5, 1.0], stamps=[0.0, 1.0, 100.0])
    b = _line_sequence("b", "w", [0.2], stamps=[0.5])
    training = TrainingSet([a, b])
    index = build_triplet_index(training, TripletConfig(min_positive_time_gap_s=10.0))
    assert index.positives[0].tolist() == [2, 3]  # a[1] too recent; b[0] is another drive
    weak = build_triplet_index(training, TripletConfig(max_positive_time_gap_s=5.0))
    assert weak.positives[0].tolist() == [1]  # only its own sequence, within 5 s


def test_self_positive_makes_every_frame_a_query():
    a = _line_sequence("a", "w", [0.0, 50.0])
    index = build_triplet_index(TrainingSet([a]), TripletConfig(self_positive=True))
    assert index.queries.tolist() == [0, 1]
    assert index.positive_choices(1).tolist() == [1]


def test_closest_valid_respects_the_mask():
    queries = np.array([[1.0, 0.0]])
    candidates = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    match = closest_valid(queries, candidates, np.array([[False, True, True]]))
    assert match.index.tolist() == [1] and match.squared_distance[0] == pytest.approx(2.0)
    none = closest_valid(queries, candidates, np.zeros((1, 3), dtype=bool))
    assert none.index.tolist() == [-1] and np.isinf(none.squared_distance[0])


def _mining_case():
    # frames 0..5 on a line in one world: 0,1 near each other; 2..5 far away
    seq = _line_sequence("a", "w", [0.0, 1.0, 50.0, 100.0, 150.0, 200.0])
    index = build_triplet_index(TrainingSet([seq]), TripletConfig())
    plan = SubsetPlan(queries=np.array([0]), positives=np.array([1]), negatives=np.array([1, 2, 3, 4, 5]))
    return index, plan


def test_mining_picks_the_hardest_valid_negative():
    index, plan = _mining_case()
    frames = np.arange(6)
    descriptors = np.array([[1, 0], [0.6, 0.8], [0, 1], [0.9, 0.1], [-1, 0], [0.7, 0.7]], dtype=np.float64)
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    result = mine_triplets(plan, index, descriptors, frames, margin=0.1)
    # frame 1 is closest overall but is a positive, never a negative; frame 3 is the hardest negative
    assert [(t.query, t.positive, t.negative) for t in result.triplets] == [(0, 1, 3)]
    assert result.num_skipped == 0


def test_mining_skips_queries_without_a_violating_negative():
    index, plan = _mining_case()
    descriptors = np.array([[1, 0], [1, 0], [0, 1], [0, 1], [-1, 0], [0, -1]], dtype=np.float64)
    result = mine_triplets(plan, index, descriptors, np.arange(6), margin=0.1)
    assert result.triplets == () and result.num_easy == 1


def test_plan_subset_draws_positives_of_each_query():
    seq = _line_sequence("a", "w", np.arange(20, dtype=float) * 3.0)
    index = build_triplet_index(TrainingSet([seq]), TripletConfig(positive_radius_m=3.5))
    plan = plan_subset(index, index.queries, num_negatives=8, rng=np.random.default_rng(0))
    assert plan.negatives.size == 8 and np.unique(plan.negatives).size == 8
    for q in plan.queries:
        assert np.isin(index.positives[q], plan.positives).any()


def test_interpolate_poses_midway_and_refuses_out_of_range():
    poses = np.stack([make_transform(translation=[0, 0, 0]), make_transform(translation=[2, 0, 0])])
    poses[1, :3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])  # 90 deg yaw
    mid = interpolate_poses(np.array([0.0, 1.0]), poses, np.array([0.5]))[0]
    assert mid[0, 3] == pytest.approx(1.0)
    assert np.degrees(np.arctan2(mid[1, 0], mid[0, 0])) == pytest.approx(45.0)
    with pytest.raises(DatasetError, match="outside the reference"):
        interpolate_poses(np.array([0.0, 1.0]), poses, np.array([1.5]))


def test_training_set_refuses_duplicate_names():
    a = _line_sequence("a", "w", [0.0])
    with pytest.raises(DatasetError, match="unique"):
        TrainingSet([a, a])
