"""Descriptor evaluation figures on a toy drive with a return leg."""

from dataclasses import replace

import numpy as np
import pytest
import torch
from test_verification_scenes import box_scene, keypoint_pairs, planar_pose

from salsa_core.config.train import TrainPreprocessConfig
from salsa_core.geometry import transform_points
from salsa_core.train.evaluate import SpectralGVReranking, evaluate_descriptors, format_table, sequence_descriptors
from salsa_core.train.toy import PointMlpModel, toy_sequence


def test_position_as_descriptor_is_perfect_and_noise_is_not():
    drive = toy_sequence(0, scans=20)  # out in 0..90 s, back in 100..190 s
    perfect = evaluate_descriptors(drive.poses[:, :3, 3].astype(np.float32), drive, "oracle", map_duration_s=100.0)
    assert perfect.retrieval.num_queries == 10
    assert perfect.row()["R@1_5m"] == 1.0 and perfect.row()["MRR"] == 1.0
    noise = np.random.default_rng(0).normal(size=(20, 8)).astype(np.float32)
    random = evaluate_descriptors(noise, drive, "noise", map_duration_s=100.0)
    assert random.row()["R@1_5m"] < 0.5
    table = format_table([perfect, random])
    assert "oracle" in table and "100.0" in table


def test_sequence_descriptors_are_unit_norm_per_scan():
    torch.manual_seed(0)
    descriptors = sequence_descriptors(PointMlpModel(), toy_sequence(1, scans=6), TrainPreprocessConfig(ground_height_m=None))
    assert descriptors.shape == (6, 16)
    np.testing.assert_allclose(np.linalg.norm(descriptors, axis=1), 1.0, atol=1e-5)


def test_spectral_gv_reranking_prefers_the_geometric_match_over_the_nearer_descriptor():
    rng = np.random.default_rng(4)
    pair = keypoint_pairs(box_scene(rng).astype(np.float32), planar_pose(3.0, -1.0, 0.4), rng, count=1200, outlier_fraction=0.5)
    other = box_scene(rng).astype(np.float32)[:1200]
    distractor = replace(pair.match, keypoints=other, local_features=rng.normal(size=(1200, 16)).astype(np.float32))
    # scans 0 (the true match) and 1 (another place) form the map; scan 2 is the query, whose
    # global descriptor lies nearer the distractor's
    unit = np.eye(256, dtype=np.float32)
    scans = [replace(pair.match, global_descriptor=unit[0]), replace(distractor, global_descriptor=unit[1]),
             replace(pair.query, global_descriptor=(0.4 * unit[0] + 0.9 * unit[1]) / np.hypot(0.4, 0.9))]
    positions = np.array([[0.0, 0.0, 0.0], [80.0, 0.0, 0.0], [3.0, -1.0, 0.0]])
    reranking = SpectralGVReranking(scans, positions)
    (result,) = reranking.scores.score([(2, [1, 0])])
    scores = result.scores
    assert scores[1] > 3 * scores[0] > 0
    chosen, declined = reranking.sequential()([(2, [1, 0]), (1, [])])
    assert chosen.match_index == 0 and chosen.acceptance_distance == pytest.approx(-scores[1])
    assert declined is None
    map_query = reranking.map_query(np.array([0.0, 1.0, 100.0]), map_duration_s=50.0)  # map = scans 0, 1
    assert list(map_query([(0, [1, 0]), (0, [])])) == [[0, 1], []]


def test_sequential_acceptance_is_the_best_ranking_score_when_a_nearer_scan_ranks_first():
    """Two map scans of the query's place, 7 m and 1 m away; the nearer one has a few features
    fewer and scores a little less. It ranks first (nearest first), and the query's acceptance
    distance is minus the best ranking score, the farther scan's, not the first-ranked's."""
    rng = np.random.default_rng(8)
    scene = box_scene(np.random.default_rng(0)).astype(np.float32)
    T_far_query = planar_pose(7.0, 0.0, 0.2)
    far = keypoint_pairs(scene, T_far_query, rng, count=1500, outlier_fraction=0.5)
    near_features = far.match.local_features.copy()
    near_features[rng.random(len(near_features)) < 0.05] = rng.normal(size=16)
    T_near_far = planar_pose(1.0, 0.0, 0.1) @ np.linalg.inv(T_far_query)
    near_keypoints = transform_points(T_near_far, far.match.keypoints).astype(np.float32)
    unit = np.eye(256, dtype=np.float32)
    scans = [replace(far.match, global_descriptor=unit[0]), replace(far.match, keypoints=near_keypoints, local_features=near_features, global_descriptor=unit[1]),
             replace(far.query, global_descriptor=unit[2])]
    positions = np.array([[7.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    reranking = SpectralGVReranking(scans, positions)
    (result,) = reranking.scores.score([(2, [0, 1])])
    assert result.ranking_scores[1] < result.ranking_scores[0]
    (chosen,) = reranking.sequential()([(2, [0, 1])])
    assert chosen.match_index == 1
    assert chosen.acceptance_distance == pytest.approx(-result.ranking_scores[0])


@pytest.mark.parametrize("top", [5, 8])
def test_the_rerank_hooks_get_the_top_entries_asked_for(top):
    drive = toy_sequence(0, scans=20)  # the map: the 10 scans of the first 100 s
    positions = drive.poses[:, :3, 3].astype(np.float32)
    seen: dict[str, list[int]] = {"map": [], "sequential": []}

    def map_hook(jobs):
        for _, candidates in jobs:
            seen["map"].append(len(candidates))
            yield list(reversed(candidates))

    def sequential_hook(jobs):
        for _, candidates in jobs:
            seen["sequential"].append(len(candidates))
            yield None

    evaluation = evaluate_descriptors(positions, drive, "reversed", map_duration_s=100.0, top=top, rerank=map_hook, sequential_rerank=sequential_hook)
    assert seen["map"] == [top] * 10
    assert max(seen["sequential"]) == top and min(seen["sequential"]) >= 1
    assert evaluation.row()["R@1_5m"] < 1.0  # the reversed order reached the figures
