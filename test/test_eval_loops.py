"""Accepted loops scored against ground-truth keyframe positions."""

import numpy as np
import pytest

from salsa_core.eval.loops import evaluate_loops
from salsa_core.types import DescriptorMatch, LoopCandidate


def loop(query_id: int, match_id: int) -> LoopCandidate:
    return LoopCandidate(query_id=query_id, match_id=match_id, rank=0, match=DescriptorMatch(0.1))


@pytest.fixture
def out_and_back():
    """Keyframes 0..9 every 10 s, 10 m apart along x; keyframes 10..14 come back over 9, 7, 5, 3, 1
    plus 1 m of y offset (so the revisits of 10..14 are keyframes 9, 7, 5, 3, 1)."""
    x = np.concatenate([np.arange(10) * 10.0, [90.0, 70.0, 50.0, 30.0, 10.0]])
    y = np.concatenate([np.zeros(10), np.ones(5)])
    poses = {}
    for i, (xi, yi) in enumerate(zip(x, y)):
        T = np.eye(4)
        T[:3, 3] = [xi, yi, 0.0]
        poses[i] = T
    stamps = {i: 10.0 * i for i in range(15)}
    return poses, stamps


def test_precision_and_recall(out_and_back):
    poses, stamps = out_and_back
    loops = [loop(11, 7), loop(12, 5), loop(12, 6), loop(13, 0), loop(14, 1)]
    # distances: 1 m (true), 1 m (true), ~10 m (ambiguous), ~30 m (false), 1 m (true)
    result = evaluate_loops(loops, poses, stamps)
    assert (result.num_accepted, result.num_true, result.num_false, result.num_ambiguous) == (5, 3, 1, 1)
    assert result.precision == pytest.approx(0.75)
    assert result.is_true.tolist() == [True, True, False, False, True]
    assert result.is_false.tolist() == [False, False, False, True, False]
    np.testing.assert_allclose(result.loop_distances_m[[0, 2]], [1.0, np.hypot(10.0, 1.0)])
    # keyframe 10 (the first back at x = 90) is within 30 s of keyframe 9: not a revisit
    assert result.num_revisits == 4
    assert result.num_revisits_closed == 3 and result.recall == pytest.approx(0.75)


def test_radii_are_parameters(out_and_back):
    poses, stamps = out_and_back
    loops = [loop(12, 6)]  # ~10 m
    assert evaluate_loops(loops, poses, stamps, true_radius_m=12.0).num_true == 1
    assert evaluate_loops(loops, poses, stamps, false_radius_m=5.0).num_false == 1
    with pytest.raises(ValueError, match="false_radius_m"):
        evaluate_loops(loops, poses, stamps, true_radius_m=5.0, false_radius_m=3.0)


def test_no_loops_and_unknown_keyframes(out_and_back):
    poses, stamps = out_and_back
    result = evaluate_loops([], poses, stamps)
    assert result.precision == 1.0 and result.recall == 0.0 and result.num_revisits == 4
    with pytest.raises(KeyError, match="99"):
        evaluate_loops([loop(99, 1)], poses, stamps)


def test_loop_pose_errors_flag_a_wrong_relative_pose(out_and_back):
    from salsa_core.eval.loops import loop_pose_errors
    from salsa_core.geometry import invert_transform, make_transform, yaw_matrix

    poses, _ = out_and_back
    exact = invert_transform(poses[7]) @ poses[11]
    shifted = exact @ make_transform(translation=[0.3, 0.0, 0.0])
    rotated = exact @ make_transform(rotation=yaw_matrix(np.radians(5.0))[:3, :3])
    result = loop_pose_errors([(loop(11, 7), exact), (loop(11, 7), shifted), (loop(11, 7), rotated)], poses, tolerance_m=0.5, tolerance_deg=3.0)
    np.testing.assert_allclose(result.translation_m, [0.0, 0.3, 0.0], atol=1e-9)
    np.testing.assert_allclose(result.rotation_deg, [0.0, 0.0, 5.0], atol=1e-6)
    assert result.num_wrong == 1
    assert result.summary()["loop_pose_error_max_m"] == pytest.approx(0.3)
    with pytest.raises(KeyError, match="99"):
        loop_pose_errors([(loop(99, 7), exact)], poses)


def test_revisit_errors_measure_the_offset_between_passes(out_and_back):
    from salsa_core.eval.loops import revisit_errors

    poses, stamps = out_and_back
    drifted = {i: T.copy() for i, T in poses.items()}
    for i in range(10, 15):
        drifted[i][:3, 3] += [0.0, 0.5 * (i - 9), 0.0]  # the return pass drifts sideways
    errors = revisit_errors(poses, drifted, stamps, radius_m=4.0, exclusion_s=30.0)
    # revisits: 11..14 (10 is within 30 s of 9); each is off by its drift
    np.testing.assert_allclose(errors, [1.0, 1.5, 2.0, 2.5])
    assert revisit_errors(poses, poses, stamps).max() == pytest.approx(0.0)


def test_only_the_named_queries_count_as_revisits(out_and_back):
    """A replay against a loaded map names its own keyframes: the map's revisits of itself, which
    that replay did not decide, are not counted (here 13 and 14 stand for the map's)."""
    poses, stamps = out_and_back
    loops = [loop(11, 7), loop(14, 1)]
    every = evaluate_loops(loops, poses, stamps)
    own = evaluate_loops(loops, poses, stamps, queries={10, 11, 12})
    assert (every.num_revisits, every.num_revisits_closed) == (4, 2)
    assert (own.num_revisits, own.num_revisits_closed) == (2, 1) and own.recall == 0.5
    assert (own.num_true, own.num_accepted) == (2, 2), "the loops themselves are all scored"
