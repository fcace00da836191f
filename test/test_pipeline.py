"""LoopClosurePipeline end to end on simulated drives: loops at true revisits, no false loop,
drift removed; the corridor's repeated bays; inline == thread == process workers; sessions saved and
reloaded; a dead worker process is an error, not a hang."""

from __future__ import annotations

import dataclasses
import logging
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from salsa_core.config import load_config
from salsa_core.descriptor.extractor import DescriptorExtractor
from salsa_core.eval.replay_metrics import evaluate_replay
from salsa_core.geometry import invert_transform, make_transform, yaw_matrix
from salsa_core.keyframe_runner import ThreadRunner
from salsa_core.map_cloud import MAP_VOXEL_SIZE_M, merge_keyframe_clouds
from salsa_core.pipeline import KeyframeWorkerError, LoopClosurePipeline
from salsa_core.replay import replay
from salsa_core.sim import simulate_sequence, simulation_preset
from salsa_core.session import SessionData, SessionFileError, read_session, write_session
from salsa_core.types import GateFailure, LoopDecision

SHORT_DRIVE = {"max_scans": 150, "sensor": {"columns": 512}}
"""The demo world's first 15 s (no revisit), cheap enough for the session and threading tests."""


def _config(**overrides):
    # The simulator stamps each cloud at its sweep's first firing.
    return load_config(None, {"stamp_reference": "sweep_start", **overrides})


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """The built-in demo drive (3 minutes, 16 beams, same- and opposite-direction revisits)
    replayed with the default (Scan Context + ICP) pipeline, and its session saved."""
    sequence = simulate_sequence(simulation_preset("demo"))
    session = tmp_path_factory.mktemp("demo") / "demo.session"
    with LoopClosurePipeline(_config(worker="thread", queue_full="wait")) as pipeline:
        run = replay(pipeline, sequence.clouds(), total=len(sequence), progress=False)
        pipeline.save(session)
    return run, evaluate_replay(run, sequence.ground_truth()), read_session(session), sequence


def test_demo_loops_close_true_revisits_only(demo_run):
    run, evaluation, _, _ = demo_run
    assert not run.skipped
    assert evaluation.revisits > 0
    assert evaluation.loops_true > 0
    assert evaluation.loop_recall >= 0.5, evaluation
    assert evaluation.loops_false == 0, evaluation
    assert evaluation.loops_wrong_pose == 0, evaluation


def test_demo_loop_closure_removes_drift(demo_run):
    """The 16-beam odometry drifts about 1 m, mostly in height. Loop closure draws the two passes
    of a street on top of each other (the revisit offset) and lowers the ATE; it cannot undo the
    height drift of stretches that are never revisited, so the ATE falls less than the offset."""
    _, evaluation, _, _ = demo_run
    assert evaluation.ate_odometry_m > 0.5 and evaluation.revisit_error_odometry_m > 0.5, "the demo must drift for this test to mean anything"
    assert evaluation.revisit_error_corrected_m < 0.3 * evaluation.revisit_error_odometry_m, evaluation
    assert evaluation.ate_corrected_m < 0.9 * evaluation.ate_odometry_m, evaluation


def test_the_demo_map_cloud_is_its_keyframes_placed_by_the_corrected_poses_and_sharper_than_odometry(demo_run):
    """The replay's map cloud is every keyframe's points moved by its final pose, one per 0.5 m
    voxel. Odometry drift draws a street seen twice as two offset copies, loop closure as one, so
    the corrected map occupies fewer voxels than the same keyframes placed by odometry."""
    run, _, session, sequence = demo_run
    clouds = {kf.id: kf.points for kf in session.keyframes}
    assert set(clouds) == set(run.keyframe_poses)
    corrected = merge_keyframe_clouds(clouds, run.keyframe_poses, MAP_VOXEL_SIZE_M)
    np.testing.assert_array_equal(run.map_points, corrected)
    assert run.map_points.dtype == np.float32 and len(run.map_points) > 10_000
    odometry = merge_keyframe_clouds(clouds, run.keyframe_odometry, MAP_VOXEL_SIZE_M)
    ids = sorted(clouds)
    truth = merge_keyframe_clouds(clouds, dict(zip(ids, sequence.trajectory.pose_at([run.keyframe_stamps[i] for i in ids]))), MAP_VOXEL_SIZE_M)
    assert len(corrected) < len(odometry), (len(truth), len(corrected), len(odometry))


@pytest.mark.parametrize("descriptor", ["scan_context"])
def test_corridor_repeated_bays_give_no_false_loop(descriptor):
    """Three passes through identical bays (6 m apart): every bay looks like the others. A false
    loop here is a registration onto the wrong bay, which the loop pose error exposes."""
    overrides = {"sensor": {"columns": 512}}
    sequence = simulate_sequence(simulation_preset("corridor", overrides))
    with LoopClosurePipeline(_config(descriptor=descriptor)) as pipeline:
        run = replay(pipeline, sequence.clouds(), total=len(sequence), progress=False)
    evaluation = evaluate_replay(run, sequence.ground_truth(), true_radius_m=2.0, false_radius_m=6.0)
    assert any(not d.accepted for d in run.decisions), "the corridor must propose aliased candidates"
    assert evaluation.loops_false == 0, evaluation
    assert evaluation.loops_wrong_pose == 0, evaluation


@pytest.fixture(scope="module")
def short_drive():
    return simulate_sequence(simulation_preset("demo", SHORT_DRIVE))


def _clouds(sequence, time_shift_s: float = 0.0):
    for cloud in sequence.clouds():
        yield dataclasses.replace(cloud, stamp=cloud.stamp + time_shift_s)


WORKERS = {
    "inline": {"worker": "inline"},
    "thread": {"worker": "thread"},
    "process": {"worker": "process"},
    "process, describing in order": {"worker": "process", "worker_describe_ahead": False},
}
"""Each runner, and the worker process with and without its describe-ahead thread."""


def test_thread_and_process_workers_equal_inline(short_drive):
    runs = {}
    for worker, settings in WORKERS.items():
        with LoopClosurePipeline(_config(**settings, queue_full="wait")) as pipeline:
            runs[worker] = replay(pipeline, _clouds(short_drive), progress=False)
    inline = runs["inline"]
    assert inline.keyframe_stamps, "the drive must make keyframes"
    for worker in list(WORKERS)[1:]:
        other = runs[worker]
        np.testing.assert_allclose(inline.T_odom_sensor, other.T_odom_sensor)
        assert inline.keyframe_stamps == other.keyframe_stamps, worker
        assert [(d.candidate.query_id, d.candidate.match_id, d.accepted) for d in inline.decisions] == [
            (d.candidate.query_id, d.candidate.match_id, d.accepted) for d in other.decisions
        ], worker
        assert set(other.keyframe_poses) == set(inline.keyframe_poses), worker
        for kf, T in inline.keyframe_poses.items():
            np.testing.assert_allclose(other.keyframe_poses[kf], T, atol=1e-9)
        assert other.stats.keyframes == inline.stats.keyframes and other.stats.queue_depth == 0, worker
        assert other.stats.loops_accepted == inline.stats.loops_accepted, worker
        assert set(other.stats.stage_ms) == set(inline.stats.stage_ms), worker
    # Scan Context: 20 x 60 float32 bins + a 20-d ring key per keyframe, plus the index row.
    assert 20 * 60 * 4 < inline.stats.database_bytes_per_keyframe < 20 * 60 * 4 * 4
    assert runs["process"].stats.database_bytes_per_keyframe == inline.stats.database_bytes_per_keyframe


class _SlowExtractor:
    """Wraps the real extractor and sleeps, so the worker falls behind."""

    def __init__(self, inner, delay_s: float):
        self.inner, self.delay_s = inner, delay_s

    def compute(self, points):
        time.sleep(self.delay_s)
        return self.inner.compute(points)


class _SlowSalsa(DescriptorExtractor):
    """The shipped SALSA extractor, slower by ``delay_s`` per keyframe, recording which views each
    keyframe got ("all" or "as seen"; in the process that describes it)."""

    def __init__(self, config, delay_s: float):
        super().__init__(config)
        self.delay_s = delay_s
        self.views: list[str] = []

    def compute(self, points):
        time.sleep(self.delay_s)
        self.views.append("all")
        return super().compute(points)

    def compute_as_seen(self, points):
        time.sleep(self.delay_s)
        self.views.append("as seen")
        return super().compute_as_seen(points)


class _FailingExtractor:
    """Wraps the real extractor, logs the thread each scan is described on, and fails on one call."""

    def __init__(self, inner, failing_call: int):
        self.inner, self.failing_call, self.calls = inner, failing_call, 0

    def compute(self, points):
        self.calls += 1
        logging.getLogger("test.extractor").warning("describing call %d", self.calls)
        if self.calls == self.failing_call:
            raise ValueError("this scan cannot be described")
        return self.inner.compute(points)


@pytest.mark.parametrize(("worker", "describer"), [("thread", "salsa-keyframes"), ("process", "salsa-describe-ahead"), ("process, describing in order", "MainThread")])
def test_a_keyframe_that_cannot_be_described_is_left_out_and_the_rest_go_on(short_drive, caplog, worker, describer):
    """The third keyframe's descriptor fails: the error is logged, that keyframe joins neither
    the pose graph nor the database, every other keyframe does, in order. The worker process
    describes on its describe-ahead thread unless ``worker_describe_ahead`` is off."""
    from salsa_core.factories import make_extractor

    config = _config(**WORKERS[worker], queue_full="wait")
    with caplog.at_level(logging.WARNING):
        with LoopClosurePipeline(config, extractor=_FailingExtractor(make_extractor(config), failing_call=3)) as pipeline:
            run = replay(pipeline, _clouds(short_drive), progress=False)
    described = [r for r in caplog.records if r.name == "test.extractor"]
    assert len(described) > 5 and {r.threadName for r in described} == {describer}
    assert sum("keyframe 2 failed" in r.getMessage() for r in caplog.records) == 1
    assert "this scan cannot be described" in caplog.text  # the traceback is logged
    assert sorted(run.keyframe_poses) == sorted(run.keyframe_stamps) == [k for k in range(len(described)) if k != 2]


class _BrokenVerifier:
    """A verifier that raises on every query with candidates."""

    def verify(self, query, candidates, T_match_query_odom=None):
        raise RuntimeError("this verifier is broken")


@pytest.mark.parametrize("worker", ["inline", "process"])
def test_a_keyframe_whose_verification_fails_stays_in_the_map_and_its_session_loads(short_drive, caplog, tmp_path, worker):
    """Every verification raises (candidates from the second keyframe on: no exclusion window):
    the error and its traceback are logged per keyframe, every keyframe still joins the graph and
    the database, and the saved session loads with all of them."""
    config = _config(worker=worker, queue_full="wait", database={"exclude_recent_s": 0.0})
    with caplog.at_level(logging.ERROR):
        with LoopClosurePipeline(config, verifier=_BrokenVerifier()) as pipeline:
            run = replay(pipeline, _clouds(short_drive), progress=False)
            pipeline.save(tmp_path / "map.salsa")
    failures = [r for r in caplog.records if "verifying its" in r.getMessage()]
    assert len(failures) == len(run.keyframe_poses) - 1 > 3
    assert "this verifier is broken" in caplog.text
    loaded = read_session(tmp_path / "map.salsa", config.retrieval_database())
    assert sorted(kf.id for kf in loaded.keyframes) == sorted(run.keyframe_poses) == list(range(len(failures) + 1))
    assert len(loaded.database) == len(loaded.keyframes)


class _RecordingExtractor:
    """Wraps the real extractor and keeps every cloud it is asked to describe."""

    def __init__(self, inner):
        self.inner, self.clouds = inner, []

    def compute(self, points):
        self.clouds.append(np.array(points))
        return self.inner.compute(points)


def test_keyframes_merge_the_last_scans_in_the_keyframe_frame(short_drive):
    """keyframes.accumulate_scans = 3: odometry and keyframe choice are unchanged; each keyframe's
    descriptor sees its own scan (last, untouched) after the two before it, mapped into its frame."""
    from scipy.spatial import cKDTree

    from salsa_core.factories import make_extractor

    runs = {}
    for scans in (1, 3):
        config = _config(worker="inline", keyframes={"accumulate_scans": scans})
        recorder = _RecordingExtractor(make_extractor(config))
        with LoopClosurePipeline(config, extractor=recorder) as pipeline:
            runs[scans] = (replay(pipeline, _clouds(short_drive), progress=False), recorder.clouds)
    (single_run, single), (merged_run, merged) = runs[1], runs[3]
    np.testing.assert_allclose(merged_run.T_odom_sensor, single_run.T_odom_sensor)
    assert merged_run.keyframe_stamps == single_run.keyframe_stamps and len(merged) == len(single) > 3
    T = merged_run.T_odom_sensor
    ratios = []
    for keyframe_id in range(1, len(single)):
        one, many = single[keyframe_id], merged[keyframe_id]
        assert len(many) > 2.5 * len(one)
        np.testing.assert_allclose(many[-len(one):], one, atol=1e-6)
        earlier = many[: -len(one)]
        scan = int(np.flatnonzero(merged_run.keyframe_of_scan == keyframe_id)[0])
        undo = invert_transform(invert_transform(T[scan]) @ T[scan - 1])
        wrong = earlier @ (undo @ undo)[:3, :3].T + (undo @ undo)[:3, 3]  # mapped the opposite way
        tree = cKDTree(one)
        # nearest-neighbour distance to the keyframe's own scan (m): the same surfaces when mapped right
        ratios.append(np.median(tree.query(earlier)[0]) / np.median(tree.query(wrong)[0]))
    assert max(ratios) < 1.0 and np.median(ratios) < 0.7, ratios


class _CandidateCounter:
    """A verifier that refuses every candidate and records how many each keyframe was given."""

    def __init__(self):
        self.counts: list[int] = []

    def verify(self, query, candidates, T_match_query_odom=None):
        self.counts.append(len(candidates))
        return [LoopDecision(candidate, False, None, {}, GateFailure("min_overlap", 0.0, 0.5)) for _, candidate in candidates]


@pytest.mark.parametrize(("descriptor", "rerank_top_k", "expected"), [("scan_context", 20, 5), ("salsa", 20, 20), ("salsa", 8, 8)])
def test_the_verifier_gets_the_descriptors_number_of_candidates(short_drive, descriptor, rerank_top_k, expected):
    """Scan Context's verifier gets database.top_k candidates per keyframe, SALSA's
    salsa_gates.rerank_top_k (SpectralGV re-ranks them); the same Scan Context descriptors
    stand in for both, so only the configured number differs."""
    from salsa_core.factories import make_extractor

    config = _config(worker="inline", descriptor=descriptor, database={"exclude_recent_s": 0.0}, salsa_gates={"rerank_top_k": rerank_top_k})
    counter = _CandidateCounter()
    with LoopClosurePipeline(config, extractor=make_extractor(_config()), verifier=counter) as pipeline:
        replay(pipeline, _clouds(short_drive), progress=False)
    assert len(counter.counts) > expected + 1
    assert max(counter.counts) == expected and counter.counts[:expected] == list(range(1, expected + 1))  # each earlier keyframe, up to the number


@pytest.mark.parametrize("worker", ["thread", "process"])
def test_a_full_queue_drops_keyframes_with_a_warning(short_drive, caplog, worker):
    from salsa_core.factories import make_extractor

    config = _config(worker=worker, queue_size=1, queue_full="drop", keyframes={"min_distance_m": 0.0})
    with caplog.at_level(logging.WARNING, logger="salsa_core.pipeline"):
        with LoopClosurePipeline(config, extractor=_SlowExtractor(make_extractor(config), 0.5)) as pipeline:
            for cloud in list(short_drive.clouds())[:20]:
                pipeline.process_scan(cloud.points, cloud.times, cloud.stamp)
        stats = pipeline.stats()  # after close: the queued keyframes are done
    assert stats.keyframes_dropped > 0
    assert stats.keyframes + stats.keyframes_dropped == 20
    assert any("dropped keyframe" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize(("worker", "queue_full"), [("thread", "drop"), ("process", "drop"), ("thread", "wait")])
def test_a_salsa_worker_behind_sheds_the_turned_views_before_it_drops_keyframes(short_drive, caplog, worker, queue_full):
    """Keyframes queued while shed_turned_views_at wait are described as seen only, and counted;
    never when the pipeline waits for the worker (replay), where nothing is dropped either."""
    config = _config(worker=worker, descriptor="salsa", queue_size=3, queue_full=queue_full, shed_turned_views_at=1, keyframes={"min_distance_m": 0.0})
    extractor = _SlowSalsa(config.salsa, 0.3)
    with caplog.at_level(logging.INFO, logger="salsa_core.pipeline"):
        with LoopClosurePipeline(config, extractor=extractor) as pipeline:
            for cloud in list(short_drive.clouds())[:12]:
                pipeline.process_scan(cloud.points, cloud.times, cloud.stamp)
        stats = pipeline.stats()  # after close: the queued keyframes are done
    assert stats.keyframes + stats.keyframes_dropped == 12
    shed_notes = [r for r in caplog.records if "described without its turned query views" in r.getMessage()]
    if queue_full == "wait":
        assert stats.keyframes == 12 and stats.keyframes_as_seen == 0 and not shed_notes
        assert extractor.views == ["all"] * 12
        return
    assert 0 < stats.keyframes_as_seen < stats.keyframes and shed_notes
    if worker == "thread":  # the extractor is this process's
        assert extractor.views.count("as seen") == stats.keyframes_as_seen and len(extractor.views) == stats.keyframes
        assert extractor.views[0] == "all", "the first keyframe finds the queue empty"


@pytest.mark.parametrize("worker", ["inline", "process"])
def test_saved_session_relocalises_a_second_drive(short_drive, tmp_path, worker):
    """Session 0 drives the route and is saved; a new pipeline loads it and drives the same route
    again (new sensor noise, an hour later): its keyframes close loops against session 0 with the
    true relative pose, and the second drive ends up in session 0's map frame."""
    path = tmp_path / "map.salsa"
    with LoopClosurePipeline(_config(worker=worker, queue_full="wait")) as first:
        first_run = replay(first, _clouds(short_drive), progress=False)
        first.save(path)

    second_drive = simulate_sequence(simulation_preset("demo", {**SHORT_DRIVE, "noise_seed": 1}))
    with LoopClosurePipeline.load(path, _config(worker=worker, queue_full="wait")) as second:
        assert second.stats().keyframes == len(first_run.keyframe_stamps)
        assert set(second.keyframe_stamps()) == set(first_run.keyframe_stamps)
        second_run = replay(second, _clouds(second_drive, 3600.0), progress=False)
        poses = second.corrected_keyframe_poses()
        second.save(tmp_path / "both.salsa")

    # The loops reported accepted are the graph's loops, at most icp_gates.max_accepted per keyframe.
    graph = read_session(tmp_path / "both.salsa").graph
    accepted = sorted((d.candidate.query_id, d.candidate.match_id) for d in first_run.decisions + second_run.decisions if d.accepted)
    assert sorted(zip(graph["loop_query_ids"].tolist(), graph["loop_match_ids"].tolist())) == accepted
    per_keyframe = np.bincount([query for query, _ in accepted])
    assert per_keyframe.max() <= second.config.icp_gates.max_accepted

    cross = [d for d in second_run.decisions if d.accepted and d.candidate.match_id in first_run.keyframe_stamps]
    assert len(cross) >= 3, "the second drive must relocalise against the saved session"
    held = [d for d in second_run.decisions if d.failure is not None and d.failure.gate == "cross_session_confirmations"]
    assert held and held[0].candidate.query_id <= min(d.candidate.query_id for d in cross), "the first loop to the saved map waits for a confirmation"
    assert all(d.scores["cross_session_agreeing"] >= 2 for d in cross)
    # Once a loop has tied the new session to the map frame, its candidates get the graph's prediction.
    joined = cross[0].candidate.query_id
    assert not any("correction_m" in d.scores for d in cross if d.candidate.query_id == joined)
    later = [d for d in cross if d.candidate.query_id > joined]
    assert later and all("correction_m" in d.scores for d in later)
    new_ids = sorted(set(second_run.keyframe_stamps) - set(first_run.keyframe_stamps))
    assert new_ids and min(new_ids) > max(first_run.keyframe_stamps), "keyframe ids stay unique across sessions"

    def true_pose(stamp: float, shift: float) -> np.ndarray:
        """Ground truth at a keyframe stamp: both drives share the world frame and the route."""
        return short_drive.trajectory.pose_at(np.array([stamp - shift]))[0]

    errors = []
    for old in sorted(first_run.keyframe_stamps)[::5]:
        for new in new_ids[::5]:
            T_true = invert_transform(true_pose(first_run.keyframe_stamps[old], 0.0)) @ true_pose(second_run.keyframe_stamps[new], 3600.0)
            T_est = invert_transform(poses[old]) @ poses[new]
            errors.append(np.linalg.norm(T_true[:3, 3] - T_est[:3, 3]))
    assert np.median(errors) < 0.5, f"median relative position error {np.median(errors):.2f} m between the sessions"


def test_an_initial_pose_in_the_map_lets_the_first_loop_to_it_through_at_once(short_drive, tmp_path):
    """The second drive starts where the saved one did, and is told so (the map frame is the first
    drive's first keyframe): map->odom is that placement before any loop, and the first loop to the
    map, agreeing with it, needs no second keyframe's confirmation. Without it the first loop waits."""
    path = tmp_path / "map.salsa"
    with LoopClosurePipeline(_config(worker="inline")) as first:
        replay(first, _clouds(short_drive), progress=False)
        first.save(path)
    second_drive = simulate_sequence(simulation_preset("demo", {**SHORT_DRIVE, "noise_seed": 1}))
    held_back = {}
    for told in (False, True):
        with LoopClosurePipeline.load(path, _config(worker="inline")) as second:
            if told:
                hint = make_transform(yaw_matrix(np.radians(1.0)), [0.3, -0.2, 0.0])  # roughly where it starts
                second.set_initial_pose(hint)
                np.testing.assert_allclose(second.T_map_odom, hint)
            run = replay(second, _clouds(second_drive, 3600.0), progress=False)
        decisions = sorted(run.decisions, key=lambda d: d.candidate.query_id)
        first_accepted = next(d for d in decisions if d.accepted)
        held_back[told] = [d for d in decisions if d.failure is not None and d.failure.gate == "cross_session_confirmations"
                           and d.candidate.query_id <= first_accepted.candidate.query_id]
    assert held_back[False], "untold, the first loop to the map waits for a confirmation"
    assert not held_back[True], "told where it starts, the first loop agreeing with that is accepted"


def _saved_session(drive, path: Path) -> Path:
    """``path``: the session of the drive's first 30 scans."""
    with LoopClosurePipeline(_config()) as pipeline:
        for cloud in list(drive.clouds())[:30]:
            pipeline.process_scan(cloud.points, cloud.times, cloud.stamp)
        pipeline.save(path)
    return path


def test_a_damaged_session_file_is_refused(short_drive, tmp_path):
    path = _saved_session(short_drive, tmp_path / "map.salsa")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(SessionFileError):
        LoopClosurePipeline.load(path, _config())


def test_a_session_file_whose_pose_graph_and_keyframes_disagree_is_refused(short_drive, tmp_path):
    data = read_session(_saved_session(short_drive, tmp_path / "map.salsa"))
    assert len(data.keyframes) > 2
    dropped = SessionData(keyframes=data.keyframes[:-1], database=data.database, graph=data.graph)
    moved = {**data.graph, "T_odom_sensor": data.graph["T_odom_sensor"].copy()}
    moved["T_odom_sensor"][1, 0, 3] += 1.0
    for name, bad in (("dropped", dropped), ("moved", SessionData(keyframes=data.keyframes, database=data.database, graph=moved))):
        write_session(tmp_path / f"{name}.salsa", bad)
        with pytest.raises(SessionFileError, match="keyframe"):
            read_session(tmp_path / f"{name}.salsa")


def test_a_killed_worker_process_is_a_clear_error(short_drive):
    """SIGKILL the worker process: the next calls raise KeyframeWorkerError (none hangs), and close()
    still returns."""
    clouds = list(short_drive.clouds())[:10]
    pipeline = LoopClosurePipeline(_config(worker="process", queue_full="wait", keyframes={"min_distance_m": 0.0}))
    try:
        for cloud in clouds[:5]:
            pipeline.process_scan(cloud.points, cloud.times, cloud.stamp)
        pipeline.flush()
        assert pipeline.stats().keyframes == 5
        os.kill(pipeline._runner.pid, signal.SIGKILL)
        t0 = time.monotonic()
        with pytest.raises(KeyframeWorkerError, match=r"died \(killed by SIGKILL, exit code -9; out of memory\? see dmesg\)"):
            pipeline.corrected_keyframe_poses()
        assert time.monotonic() - t0 < 10.0
        with pytest.raises(KeyframeWorkerError, match="died"):
            pipeline.process_scan(clouds[5].points, clouds[5].times, clouds[5].stamp)
        with pytest.raises(KeyframeWorkerError):
            pipeline.save("/nonexistent/never.salsa")
    finally:
        t0 = time.monotonic()
        pipeline.close()
        assert time.monotonic() - t0 < 10.0


def test_a_live_pipeline_whose_worker_died_goes_on_with_odometry_and_says_why(short_drive):
    """queue_full: drop (the node's setting): after a SIGKILL of the worker, every scan still gets
    its odometry and the last map correction, its keyframes are dropped and counted, stats()
    answers with the reason, and requests to the worker raise."""
    clouds = list(short_drive.clouds())[:12]
    pipeline = LoopClosurePipeline(_config(worker="process", queue_full="drop", queue_size=50, keyframes={"min_distance_m": 0.0}))
    try:
        for cloud in clouds[:5]:
            pipeline.process_scan(cloud.points, cloud.times, cloud.stamp)
        pipeline.flush()
        before = pipeline.stats()
        assert before.keyframes == 5 and before.worker_error == ""
        T_map_odom = pipeline.T_map_odom
        os.kill(pipeline._runner.pid, signal.SIGKILL)
        deadline = time.monotonic() + 10.0
        while pipeline.stats().worker_error == "" and time.monotonic() < deadline:
            time.sleep(0.05)
        results = [pipeline.process_scan(c.points, c.times, c.stamp) for c in clouds[5:]]
        assert all(r.keyframe_id is not None for r in results)
        for result in results:
            np.testing.assert_allclose(result.T_map_sensor, result.T_map_odom @ result.T_odom_sensor)
            np.testing.assert_allclose(result.T_map_odom, T_map_odom)
        assert not np.allclose(results[0].T_odom_sensor, results[-1].T_odom_sensor), "odometry goes on"
        after = pipeline.stats()
        assert "died" in after.worker_error
        assert after.scans == 12 and after.keyframes == 5 and after.keyframes_dropped == len(results)
        with pytest.raises(KeyframeWorkerError, match="died"):
            pipeline.corrected_keyframe_poses()
    finally:
        pipeline.close()


class _SlowBackend:
    """Takes 20 ms per keyframe and counts them."""

    def __init__(self):
        self.done = 0

    def process(self, job):
        time.sleep(0.02)
        self.done += 1


def test_a_worker_thread_flush_waits_for_the_keyframes_queued_so_far_not_for_those_queued_meanwhile():
    """Another thread keeps submitting keyframes (as the node's odometry does while a session is
    saved): flush returns once those queued before it are done, long before the stream ends."""
    backend = _SlowBackend()
    runner = ThreadRunner(backend, queue_size=4)
    submitted, total = [], 200
    def produce():
        for k in range(total):
            runner.submit(k, block=True)
            submitted.append(k)
    producer = threading.Thread(target=produce)
    producer.start()
    try:
        while len(submitted) < 10:
            time.sleep(0.01)
        queued_before = len(submitted)
        runner.flush()
        assert queued_before <= backend.done < total, "flush waited for the keyframes submitted after it"
    finally:
        producer.join()
        runner.close()
    assert backend.done == total


_GROUP_SIGTERM_SCRIPT = """
import json, os, signal, sys
from salsa_core.config import load_config
from salsa_core.descriptor.extractor import DescriptorExtractor
from salsa_core.pipeline import LoopClosurePipeline
from salsa_core.sim import simulate_sequence, simulation_preset


def main(mode):
    signalled = []
    signal.signal(signal.SIGTERM, lambda *_: signalled.append(True))
    sequence = simulate_sequence(simulation_preset("demo", {"max_scans": 80, "sensor": {"columns": 512}}))
    config = load_config(None, {"stamp_reference": "sweep_start", "worker": "process", "queue_full": "wait", "keyframes": {"min_distance_m": 0.0}})
    pipeline = LoopClosurePipeline(config)
    keyframes = 0
    for index, cloud in enumerate(sequence.clouds()):
        if index == 40:
            os.killpg(0, signal.SIGTERM)  # as timeout, kill -- -PGID or systemd do: the worker gets it too
        keyframes += pipeline.process_scan(cloud.points, cloud.times, cloud.stamp).keyframe_id is not None
    if mode == "close":
        pipeline.flush()
        print(json.dumps({"signalled": bool(signalled), "made": keyframes, "in_graph": pipeline.stats().keyframes}))
        pipeline.close()


if __name__ == "__main__":
    main(sys.argv[1])
"""


@pytest.mark.parametrize("mode", ["close", "never close"])
def test_a_sigterm_to_the_whole_process_group_leaves_the_worker_to_the_pipeline(tmp_path, mode):
    """A SIGTERM to the process group reaches the worker process too. It goes on: the caller, which
    handles the signal, still gets every keyframe into the graph and closes it in order. A caller
    that never closes it still exits: the worker ends once no command has come for TERM_IDLE_S."""
    import json
    import subprocess
    import sys

    script = tmp_path / "group_sigterm.py"
    script.write_text(_GROUP_SIGTERM_SCRIPT)
    done = subprocess.run(
        [sys.executable, str(script), mode], capture_output=True, text=True, timeout=120, start_new_session=True,
        cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
    )
    assert done.returncode == 0, done.stderr[-3000:]
    if mode == "close":
        result = json.loads(done.stdout.strip().splitlines()[-1])
        assert result["signalled"] and result["made"] == result["in_graph"] == 80


def test_the_worker_process_runs_at_lower_priority_than_odometry():
    """Keyframe work yields the cores to odometry: the worker's niceness is raised by worker_niceness."""
    own = os.getpriority(os.PRIO_PROCESS, 0)
    for niceness in (0, 7):
        pipeline = LoopClosurePipeline(_config(worker="process", worker_niceness=niceness))
        try:
            pipeline.flush()  # the worker has started and answered
            assert os.getpriority(os.PRIO_PROCESS, pipeline._runner.pid) == min(19, own + niceness)
        finally:
            pipeline.close()
