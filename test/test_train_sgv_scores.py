"""SpectralGVScores: SpectralGV scores from worker processes are this process's, bit for bit, in job
order, over calls that share one start."""

from dataclasses import replace

import numpy as np
import pytest
from test_verification_scenes import box_scene, keypoint_pairs, planar_pose

from salsa_core.config.verification import SpectralGVConfig
from salsa_core.train import sgv_scores
from salsa_core.train.evaluate import SpectralGVReranking
from salsa_core.train.sgv_scores import SpectralGVScores


@pytest.fixture
def workers_for_few_jobs(monkeypatch):
    monkeypatch.setattr(sgv_scores, "MIN_SCANS_PER_WORKER", 1)


def _scans(count: int = 6) -> list:
    """Pairs of scans of one place (2k, 2k+1), each pair its own box scene, with unit global descriptors."""
    rng = np.random.default_rng(7)
    unit = np.eye(256, dtype=np.float32)
    scans = []
    for k in range(count // 2):
        pair = keypoint_pairs(box_scene(rng).astype(np.float32), planar_pose(2.0 * k, 1.0, 0.3 * k), rng, count=600, outlier_fraction=0.4)
        scans += [replace(pair.match, global_descriptor=unit[2 * k]), replace(pair.query, global_descriptor=unit[2 * k + 1])]
    return scans


def test_workers_give_this_processes_scores_in_job_order_with_one_start(workers_for_few_jobs, monkeypatch):
    scans = _scans()
    jobs = [(1, [0, 2, 4]), (3, [2, 0]), (5, [4, 2, 0, 1]), (0, [1]), (2, [3, 5])]
    config = SpectralGVConfig()
    started = []
    original_spawn_pool = sgv_scores.spawn_pool

    def spawn_pool(workers, *args):
        started.append(workers)
        return original_spawn_pool(workers, *args)

    monkeypatch.setattr(sgv_scores, "spawn_pool", spawn_pool)
    here = list(SpectralGVScores(scans, config, workers=1).score(jobs))
    assert started == []
    with SpectralGVScores(scans, config, workers=2) as scores:
        pooled = list(scores.score(jobs[:2])) + list(scores.score([])) + list(scores.score(jobs[2:]))
    assert started == [2]
    assert len(here) == len(pooled) == len(jobs)
    for a, b in zip(here, pooled):
        np.testing.assert_array_equal(a.scores, b.scores)
        np.testing.assert_array_equal(a.motions, b.motions)
        assert a.num_correspondences == b.num_correspondences
    assert here[0].scores[0] > 2 * max(here[0].scores[1:])  # scan 1's own place scores highest
    assert here[2].scores[0] > 2 * max(here[2].scores[1:])


def test_reranking_hooks_with_workers_rank_as_in_one_process(workers_for_few_jobs):
    scans = _scans()
    positions = np.array([[2.0 * (k // 2), 0.0, 0.0] for k in range(6)]) + np.array([[0, 0, 0], [0, 1, 0]] * 3)
    stamps = np.array([0.0, 100.0, 1.0, 101.0, 2.0, 102.0])
    order = np.argsort(stamps, kind="stable")
    jobs = [(0, [2, 1, 0]), (1, [0, 1]), (2, [])]  # query-set indices: scans 1, 3, 5 against the map 0, 2, 4
    rankings = []
    for workers in (1, 2):
        reranking = SpectralGVReranking([scans[i] for i in order], positions[order], workers=workers)
        rankings.append(list(reranking.map_query(stamps[order], map_duration_s=50.0)(jobs)))
    assert rankings[0] == rankings[1]
    assert rankings[0][0][0] == 0 and rankings[0][1][0] == 1 and rankings[0][2] == []


def test_workers_are_fewer_where_their_copies_would_not_fit_in_memory(workers_for_few_jobs, monkeypatch):
    scans = _scans()
    copy_bytes = sum(v.keypoints.nbytes + v.local_features.nbytes + v.global_descriptor.nbytes for d in scans for v in (d, *d.turned))
    monkeypatch.setattr(sgv_scores, "available_memory_bytes", lambda: int(6 * copy_bytes))
    assert SpectralGVScores(scans, workers=8).workers == 3  # half the memory holds 3 copies
    monkeypatch.setattr(sgv_scores, "available_memory_bytes", lambda: int(3 * copy_bytes))
    assert SpectralGVScores(scans, workers=8).workers == 1
    assert SpectralGVScores(scans, workers=1).workers == 1
