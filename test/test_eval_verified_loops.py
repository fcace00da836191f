"""Verified loops on a map/query split: what a verifier accepts is scored by its relative pose
against the ground truth, every query scan is verified, and the counts add up."""

import numpy as np
import pytest
from test_verification_scenes import box_scene, observe, planar_pose

from salsa_core.config.verification import IcpConfig, IcpGatesConfig
from salsa_core.descriptor.scan_context import ScanContextExtractor
from salsa_core.eval.retrieval import as_descriptors, split_by_time
from salsa_core.eval.verified_loops import VERIFIED_QUERY_FIELDS, format_verified_table, verify_map_queries
from salsa_core.geometry import invert_transform, make_transform
from salsa_core.train.datasets import ArraySequence
from salsa_core.types import GateFailure, LoopDecision
from salsa_core.verification.icp_verifier import IcpVerifier


def out_and_back(count: int = 20, spacing_m: float = 4.0, lateral_m: float = 1.0) -> ArraySequence:
    """Out along x (the map, first half) and back 1 m to the side (the queries), 1 s apart; each
    scan a few random points (the scripted verifiers below never look at them)."""
    half = count // 2
    xs = np.r_[np.arange(half) * spacing_m, (np.arange(half)[::-1] + 0.5) * spacing_m]
    ys = np.r_[np.zeros(half), np.full(half, lateral_m)]
    poses = np.stack([planar_pose(x, y, 0.0 if i < half else np.pi) for i, (x, y) in enumerate(zip(xs, ys))])
    rng = np.random.default_rng(0)
    clouds = [rng.normal(size=(50, 3)).astype(np.float32) for _ in range(count)]
    return ArraySequence("out_and_back", "line", clouds, poses, np.arange(count, dtype=np.float64))


class ScriptedVerifier:
    """Accepts the first candidate with the true relative pose (from the keyframes' poses, which
    are the ground truth), moved by ``offset_m`` along x (on ``offset_queries``, default every query);
    every candidate of ``reject_queries`` is rejected."""

    def __init__(self, offset_m: float = 0.0, reject_queries: frozenset[int] = frozenset(), offset_queries: frozenset[int] | None = None):
        self.offset_m, self.reject_queries, self.offset_queries = offset_m, reject_queries, offset_queries
        self.queries, self.priors, self.first_candidates = [], [], {}  # query id -> its first (match keyframe, candidate)

    def verify(self, query, candidates, T_match_query_odom=None):
        self.queries.append(query)
        self.priors.append(T_match_query_odom)
        assert all(match.session == 1 for match, _ in candidates) and query.session == 0
        self.first_candidates[query.id] = candidates[0]
        decisions = []
        for position, (match, candidate) in enumerate(candidates):
            if position > 0 or query.id in self.reject_queries:
                decisions.append(LoopDecision(candidate, False, None, {}, GateFailure("min_overlap", 0.1, 0.5)))
                continue
            offset_m = self.offset_m if self.offset_queries is None or query.id in self.offset_queries else 0.0
            T = invert_transform(match.T_odom_sensor) @ query.T_odom_sensor @ make_transform(np.eye(3), [offset_m, 0.0, 0.0])
            decisions.append(LoopDecision(candidate, True, T, {}, None))
        return decisions


def positions_as_descriptors(sequence):
    return as_descriptors(sequence.poses[:, :3, 3].astype(np.float32))


def test_true_poses_close_every_revisit_and_offset_ones_are_all_wrong():
    sequence = out_and_back()
    split = split_by_time(sequence.stamps, 10.0)
    verifier = ScriptedVerifier()
    right = verify_map_queries(positions_as_descriptors(sequence), sequence, split, verifier, "scripted")
    assert [q.id for q in verifier.queries] == list(split.query_indices)  # every query scan, in order
    assert len(right.queries) == 10 and right.num_revisits == 10  # 1-2 m from the outbound scans
    # The first query's loop waits for a second one to confirm it (icp_gates.cross_session_confirmations: 2).
    assert right.queries[0].first_rejection == "cross_session_confirmations" and not len(right.queries[0].accepted_scans)
    assert right.num_closed == 9 and right.closed_fraction == 0.9
    assert right.num_accepted == 9 and right.num_wrong == 0
    assert all(q.accepted_distance_m[0] == pytest.approx(np.hypot(2.0, 1.0)) and q.pose_error_m[0] < 1e-9 for q in right.queries[1:])
    # No prior until the second query's loop joins the sessions; then the pose graph's.
    assert all(T is None for T in verifier.priors[0] + verifier.priors[1])
    assert all(T is not None for T in verifier.priors[2])
    (match, _), prior = verifier.first_candidates[verifier.queries[-1].id], verifier.priors[-1][0]
    np.testing.assert_allclose(prior, invert_transform(match.T_odom_sensor) @ verifier.queries[-1].T_odom_sensor, atol=1e-9)
    at_once = verify_map_queries(positions_as_descriptors(sequence), sequence, split, ScriptedVerifier(), "scripted", gates=IcpGatesConfig(cross_session_confirmations=1))
    assert at_once.num_closed == at_once.num_accepted == 10

    # Loops 3 m off, all alike, confirm each other: only the pose check finds them wrong.
    wrong = verify_map_queries(positions_as_descriptors(sequence), sequence, split, ScriptedVerifier(offset_m=3.0), "offset")
    assert wrong.num_accepted == wrong.num_wrong == 9 and wrong.num_closed == 0
    assert all(q.pose_error_m[0] == pytest.approx(3.0) for q in wrong.queries[1:])
    row = wrong.row()
    assert row["wrong"] == 9 and row["closed"] == 0.0 and row["pose_error_median_m"] == 0.0  # no right loop to take a median of


def test_after_the_join_a_loop_that_agrees_with_the_prior_needs_no_neighbour_to_confirm_it():
    sequence = out_and_back()
    split = split_by_time(sequence.stamps, 10.0)
    gates = IcpGatesConfig(cross_session_window_keyframes=1)  # only the previous query scan's loops confirm
    # Queries 10 and 11 join the sessions; from then on every other query scan finds no loop, so
    # no neighbour is left to confirm the loops of 13, 15, 17 and 19: the prior alone does.
    verifier = ScriptedVerifier(reject_queries=frozenset({12, 14, 16, 18}))
    result = verify_map_queries(positions_as_descriptors(sequence), sequence, split, verifier, "sparse", gates=gates)
    closed = [q.query_scan for q in result.queries if len(q.accepted_scans)]
    assert closed == [11, 13, 15, 17, 19] and result.num_wrong == 0
    assert all(q.first_rejection == "min_overlap" for q in result.queries if q.query_scan in (12, 14, 16, 18))


def test_the_prior_is_the_pose_graphs_which_weighs_every_accepted_loop():
    sequence = out_and_back()
    # The joining loops (queries 10, 11) are 0.5 m off, all later ones exact.
    verifier = ScriptedVerifier(offset_m=0.5, offset_queries=frozenset({10, 11}))
    result = verify_map_queries(positions_as_descriptors(sequence), sequence, split_by_time(sequence.stamps, 10.0), verifier, "joined off")
    assert result.num_closed == 9 and result.num_wrong == 0

    def prior_error_m(position):
        query, (match, _) = verifier.queries[position], verifier.first_candidates[verifier.queries[position].id]
        truth = invert_transform(match.T_odom_sensor) @ query.T_odom_sensor
        return np.linalg.norm((invert_transform(truth) @ verifier.priors[position][0])[:3, 3])

    assert prior_error_m(2) == pytest.approx(0.5, abs=0.05)  # right after the join: where the joining loop put it
    assert prior_error_m(9) < 0.05  # the exact loops since have pulled the estimate back


def test_rejections_name_the_first_candidates_gate_and_rows_cover_every_query():
    sequence = out_and_back()
    result = verify_map_queries(positions_as_descriptors(sequence), sequence, split_by_time(sequence.stamps, 10.0), ScriptedVerifier(reject_queries=frozenset(range(len(sequence.stamps)))), "rejecting")
    assert result.num_accepted == 0 and result.num_closed == 0 and result.num_revisits == 10
    rows = result.query_rows()
    assert [r["query_scan"] for r in rows] == list(range(10, 20))
    assert all(set(r) == set(VERIFIED_QUERY_FIELDS) for r in rows)
    assert all(r["first_rejection"] == "min_overlap" and r["accepted_scan"] == -1 and r["candidates"] == 5 for r in rows)
    assert "rejecting | 10 | 10 | 0.0 | 0 | 0" in format_verified_table([result])


def test_queries_far_from_the_map_count_their_wrong_loops_but_are_no_revisits():
    sequence = out_and_back(lateral_m=30.0)  # the way back 30 m away: no revisit at all
    result = verify_map_queries(positions_as_descriptors(sequence), sequence, split_by_time(sequence.stamps, 10.0), ScriptedVerifier(offset_m=3.0), "far")
    assert result.num_revisits == 0 and result.closed_fraction == 0.0
    assert result.num_accepted == result.num_wrong == 9
    assert all(q.nearest_map_m >= 30.0 for q in result.queries)


def test_bad_inputs_are_refused():
    sequence = out_and_back()
    descriptors = positions_as_descriptors(sequence)
    with pytest.raises(ValueError, match="one per scan"):
        verify_map_queries(descriptors[:-1], sequence, split_by_time(sequence.stamps, 10.0), ScriptedVerifier(), "x")
    with pytest.raises(ValueError, match="--map-duration"):
        verify_map_queries(descriptors, sequence, split_by_time(sequence.stamps, 100.0), ScriptedVerifier(), "x")


def test_icp_verification_of_box_scene_revisits_closes_them_with_the_right_pose():
    """The real baseline verifier on Scan Context candidates: a drive through a box scene and back."""
    rng = np.random.default_rng(3)
    world = box_scene(rng)
    poses = [planar_pose(x, 0.0, 0.0) for x in np.arange(-20.0, 21.0, 5.0)]
    poses += [planar_pose(x, 1.5, np.pi + 0.1) for x in np.arange(18.0, -19.0, -6.0)]
    clouds = [observe(world, T, rng) for T in poses]
    sequence = ArraySequence("boxes", "boxes", clouds, np.stack(poses), np.arange(len(poses), dtype=np.float64))
    extractor = ScanContextExtractor()
    descriptors = [extractor.compute(sequence.load(i)) for i in range(len(sequence))]
    split = split_by_time(sequence.stamps, 9.0)
    result = verify_map_queries(descriptors, sequence, split, IcpVerifier(IcpConfig(), IcpGatesConfig()), "scan_context")
    assert result.num_revisits == 7
    assert result.num_closed >= 6 and result.num_wrong == 0
    assert result.row()["pose_error_median_m"] < 0.2
