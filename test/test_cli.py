"""The `salsa` command line: every command is listed, runs on tiny inputs, and refuses bad inputs
with exit code 2 and a message naming the problem."""

import csv
import json
import os
import shlex
import signal
import sys

import numpy as np
import pytest
import torch
import yaml
from typer.testing import CliRunner

from salsa_core.cli.commands import parse_overrides, training_config
from salsa_core.cli.main import app
from salsa_core.io.pcd import read_pcd
from salsa_core.io.rosbag import BagWriter
from salsa_core.io.trajectory import StampedPose, read_tum, write_tum
from salsa_core.map_cloud import MAP_VOXEL_SIZE_M
from salsa_core.session import read_session
from salsa_core.train.checkpoint import load_train_state
from salsa_core.train.toy import toy_sequence, write_kitti_folder
from salsa_core.types import PointCloud

TINY_SIM = ["--set", "sensor.beams=16", "--set", "sensor.columns=256", "--set", "sensor.rate_hz=1"]
"""The corridor preset at 1 Hz with 16 x 256 beams: 136 scans over 135 s, rendered in ~2 s."""

TINY_MODEL = {"channels": [16, 16], "head_dim": 8, "block_reps": 1, "num_tokens": 16, "fuser_depth": 1, "mixer_tokens": 8, "mixer_channels": 4, "local_dim": 8, "pca_dim": 6, "drop_path_rate": 0.0}


def tiny_train_config(data):
    return {
        "seed": 1,
        "progress": False,
        "num_threads": 1,
        "model": TINY_MODEL,
        "data": data,
        "preprocess": {"ground_height_m": None},
        "triplets": {"positive_radius_m": 3.0, "negative_radius_m": 8.0, "queries_per_subset": 6, "negatives_per_subset": 8, "mining_margin": 4.0},
        "loss": {"max_positive_pairs": 64, "hard_negative_samples": 64},
        "augment": {"enabled": False},
        "optim": {"epochs": 1, "batch_size": 3},
    }


def salsa(*args):
    result = CliRunner().invoke(app, [str(a) for a in args], env={"COLUMNS": "240"})
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        raise result.exception
    return result


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim")
    result = salsa("simulate", "--out", out, "--preset", "corridor", *TINY_SIM)
    assert result.exit_code == 0, result.output
    return out


@pytest.fixture(scope="module")
def toy_kitti(tmp_path_factory):
    """A 10-scan out-and-back toy drive (0..90 s) as a KITTI-format folder."""
    return write_kitti_folder(toy_sequence(0), tmp_path_factory.mktemp("kitti") / "toy")


@pytest.fixture(scope="module")
def trained(tmp_path_factory, toy_kitti):
    """`salsa train` on the toy folder, then `salsa fit-pca` of its checkpoint."""
    root = tmp_path_factory.mktemp("train")
    config = root / "train.yaml"
    config.write_text(yaml.safe_dump(tiny_train_config([{"kind": "kitti", "path": str(toy_kitti), "name": "toy"}])))
    result = salsa("train", "--config", config, "--out", root / "run")
    assert result.exit_code == 0, result.output
    checkpoint = root / "run" / "checkpoints" / "final.pt"
    pca = salsa("fit-pca", checkpoint, "--out", root / "pca.pt")
    assert pca.exit_code == 0, pca.output
    return {"config": config, "run": root / "run", "checkpoint": checkpoint, "pca": root / "pca.pt", "train_output": result.output, "pca_output": pca.output}


def test_help_lists_every_command():
    result = salsa("--help")
    assert result.exit_code == 0
    for command in ("simulate", "replay", "demo", "evaluate", "train", "fit-pca", "export-weights", "odometry-noise", "play"):
        assert command in result.output
    for command in ("simulate", "replay", "demo", "evaluate", "train", "fit-pca", "export-weights", "odometry-noise"):
        assert salsa(command, "--help").exit_code == 0


def test_evaluate_help_names_every_file_its_out_gets(toy_kitti, tmp_path):
    result = salsa("evaluate", toy_kitti, "--descriptor", "scan_context", "--map-duration", 50, "--verify", "--out", tmp_path)
    assert result.exit_code == 0, result.output
    written = sorted(path.name for path in tmp_path.iterdir())
    assert "verified.csv" in written and "queries.csv" in written, written
    help_text = salsa("evaluate", "--help").output
    for name in written:
        assert name in help_text, name


def test_simulate_writes_a_bag_and_ground_truth(sim_dir):
    assert (sim_dir / "bag" / "metadata.yaml").is_file()
    assert len(read_tum(sim_dir / "ground_truth.tum")) == 136 + 1  # every sweep start, and the last sweep's end
    assert yaml.safe_load((sim_dir / "simulation.yaml").read_text())["sensor"]["beams"] == 16


def test_simulate_takes_a_sensor_preset(tmp_path):
    result = salsa("simulate", "--out", tmp_path, "--preset", "corridor", "--sensor", "livox_avia", "--set", "max_scans=3", "--set", "sensor.points_per_scan=500")
    assert result.exit_code == 0, result.output
    sensor = yaml.safe_load((tmp_path / "simulation.yaml").read_text())["sensor"]
    assert sensor["model"] == "rosette" and sensor["fov_deg"] == pytest.approx(70.4)
    assert salsa("simulate", "--out", tmp_path, "--sensor", "hdl999").exit_code == 2
    no_route = salsa("simulate", "--out", tmp_path / "short", "--set", "route.duration_s=20", "--set", "route.max_attempts=3")
    assert no_route.exit_code == 2 and "lengthen route.duration_s" in no_route.output, no_route.output


def _recorded_bag(path):
    """A bag a user recorded (one odometry message), nothing beside it."""
    with BagWriter(path) as bag:
        bag.write_odometry("/odom", 1.0, np.eye(4), "odom", "base_link")
    return (path / "metadata.yaml").read_text()


def test_simulate_replaces_its_own_drive_but_keeps_a_bag_it_did_not_write(tmp_path):
    tiny = ["--preset", "corridor", *TINY_SIM, "--set", "max_scans=3"]
    metadata = _recorded_bag(tmp_path / "recorded" / "bag")
    refused = salsa("simulate", "--out", tmp_path / "recorded", *tiny)
    assert refused.exit_code == 2 and "is not a simulated drive" in refused.output and "it is kept" in refused.output, refused.output
    assert (tmp_path / "recorded" / "bag" / "metadata.yaml").read_text() == metadata
    assert sorted(p.name for p in (tmp_path / "recorded").iterdir()) == ["bag"]
    for max_scans in (3, 5):  # a re-run into its own output replaces the drive
        result = salsa("simulate", "--out", tmp_path / "sim", *tiny, "--set", f"max_scans={max_scans}")
        assert result.exit_code == 0, result.output
    assert len(read_tum(tmp_path / "sim" / "ground_truth.tum")) == 5 + 1
    assert "simulation.yaml beside it" in " ".join(salsa("simulate", "--help").output.split())


def test_demo_names_the_folder_its_results_are_in(tmp_path, monkeypatch):
    from types import SimpleNamespace

    from salsa_core.cli import commands

    written = {}

    def replayed(bag, out, *args, **kwargs):
        written["out"] = out
        return {"scans": 3, "scans_skipped": 0, "keyframes": 1, "descriptor": "scan_context", "loops_accepted": 0, "loops_rejected": 0, "ms_per_scan": 1.0}

    monkeypatch.setattr(commands, "run_simulate", lambda *args, **kwargs: SimpleNamespace(bag=tmp_path / "sim" / "bag", ground_truth_tum=None))
    monkeypatch.setattr(commands, "run_replay", replayed)
    result = salsa("demo", "--out", tmp_path)
    assert result.exit_code == 0, result.output
    assert written["out"] == tmp_path / "replay" and f"results in {tmp_path / 'replay'}/ (summary.json" in result.output


def test_demo_keeps_a_bag_it_did_not_write_in_its_sim_folder(tmp_path, monkeypatch):
    from salsa_core.cli import commands

    def replayed(*args, **kwargs):
        raise AssertionError("the demo replayed a drive it did not write")

    monkeypatch.setattr(commands, "run_replay", replayed)
    metadata = _recorded_bag(tmp_path / "sim" / "bag")
    result = salsa("demo", "--out", tmp_path)
    assert result.exit_code == 2 and "is not a simulated drive" in result.output, result.output
    assert (tmp_path / "sim" / "bag" / "metadata.yaml").read_text() == metadata


def test_replay_writes_the_trajectories_and_the_trajectory_figure(sim_dir, tmp_path):
    result = salsa("replay", sim_dir / "bag", "--reference", sim_dir / "ground_truth.tum", "--stamp-reference", "sweep_start", "--out", tmp_path)
    assert result.exit_code == 0, result.output
    assert len(read_tum(tmp_path / "corrected.tum")) == len(read_tum(tmp_path / "odometry.tum")) > 100
    assert json.loads((tmp_path / "summary.json").read_text())["scans"] == 136
    assert (tmp_path / "trajectory.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((tmp_path / "summary.json").read_text())
    map_points = read_pcd(tmp_path / "map.pcd").points
    assert summary["files"]["map_pcd"] == str(tmp_path / "map.pcd") and len(map_points) > 1000
    assert len(np.unique(np.floor(map_points / MAP_VOXEL_SIZE_M), axis=0)) == len(map_points), "one point per map voxel"
    refreshes = result.output.count("scan/s]")
    assert 1 <= refreshes <= 3, f"stderr is no terminal here: the bar is drawn at its start and end only, not {refreshes} times"


def test_progress_bars_refresh_rarely_unless_stderr_is_a_terminal():
    import io

    from salsa_core.eval.progress import LOG_INTERVAL_S, TERMINAL_INTERVAL_S, progress_interval

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    assert progress_interval(Terminal()) == TERMINAL_INTERVAL_S == 0.1
    assert progress_interval(io.StringIO()) == LOG_INTERVAL_S >= 10


SHORT_DEMO = ["--preset", "demo", "--set", "max_scans=150", "--set", "sensor.columns=512"]
"""The demo city's first 15 s at 16 x 512 beams (no revisit within it): 150 scans, rendered in ~3 s."""


def test_replay_against_a_saved_session_relocalises_and_saves_both_sessions(tmp_path):
    """The first drive is replayed and saved; the same route driven again an hour later (new sensor
    noise) relocalises against it with --map: its loops go to the map, are true with the map
    drive's reference, and the saved session holds both drives' keyframes."""
    first, second = tmp_path / "first", tmp_path / "second"
    assert salsa("simulate", "--out", first, *SHORT_DEMO).exit_code == 0
    assert salsa("simulate", "--out", second, *SHORT_DEMO, "--set", "noise_seed=1", "--set", "start_time_s=1700003600").exit_code == 0
    common = ["--stamp-reference", "sweep_start"]
    result = salsa("replay", first / "bag", "--reference", first / "ground_truth.tum", *common, "--out", tmp_path / "r1", "--save-session", tmp_path / "map.salsa")
    assert result.exit_code == 0, result.output
    alone = json.loads((tmp_path / "r1" / "summary.json").read_text())
    assert alone["map_keyframes"] == 0 and alone["loops_to_map"] == 0 and alone["evaluation"]["revisits"] == 0

    result = salsa(
        "replay", second / "bag", "--reference", second / "ground_truth.tum", "--map", tmp_path / "map.salsa",
        "--map-reference", first / "ground_truth.tum", *common, "--out", tmp_path / "r2", "--save-session", tmp_path / "both.salsa",
    )
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "r2" / "summary.json").read_text())
    evaluation = summary["evaluation"]
    assert summary["map_keyframes"] == alone["keyframes"] and summary["map_session"] == str(tmp_path / "map.salsa")
    assert summary["loops_to_map"] >= 3 and summary["loops_to_map"] == summary["loops_accepted"]
    assert evaluation["loops_true"] == summary["loops_to_map"] and evaluation["loops_false"] == 0
    assert evaluation["revisits"] == summary["keyframes"], "every keyframe of the second drive revisits the map"
    assert evaluation["loop_recall"] >= 0.9
    assert evaluation["map_offset_corrected_m"] < 0.2
    assert f"loops to it {summary['loops_to_map']}" in result.output and "offset from the loaded map" in result.output
    both = read_session(tmp_path / "both.salsa")
    assert len(both.keyframes) == alone["keyframes"] + summary["keyframes"]

    result = salsa("replay", second / "bag", "--reference", second / "ground_truth.tum", "--map", tmp_path / "map.salsa", *common, "--out", tmp_path / "r3")
    assert result.exit_code == 0, result.output
    unscored = json.loads((tmp_path / "r3" / "summary.json").read_text())
    assert unscored["loops_to_map"] >= 3 and unscored["evaluation"]["loops_true"] == 0 and unscored["evaluation"]["revisits"] == 0
    assert unscored["evaluation"]["map_offset_corrected_m"] is None


def test_replay_refuses_a_missing_map_a_map_reference_or_initial_pose_without_a_map_and_a_bad_initial_pose(sim_dir, tmp_path):
    result = salsa("replay", sim_dir / "bag", "--map", tmp_path / "nowhere.salsa", "--out", tmp_path / "out")
    assert result.exit_code == 2 and "--map" in result.output and "no such file" in result.output
    result = salsa("replay", sim_dir / "bag", "--reference", sim_dir / "ground_truth.tum", "--map-reference", sim_dir / "ground_truth.tum", "--out", tmp_path / "out")
    assert result.exit_code == 2 and "give it with --map" in result.output
    result = salsa("replay", sim_dir / "bag", "--initial-pose", "0,0,0,0", "--out", tmp_path / "out")
    assert result.exit_code == 2 and "--initial-pose places the drive in a loaded map's frame: give it with --map" in result.output
    result = salsa("replay", sim_dir / "bag", "--map", sim_dir / "bag", "--initial-pose", "1,2,90", "--out", tmp_path / "out")
    assert result.exit_code == 2 and "4 comma-separated numbers x,y,z,yaw_deg" in result.output
    assert not (tmp_path / "out").exists()


def test_replay_with_a_reference_of_another_clock_keeps_its_outputs_and_says_why_it_cannot_evaluate(sim_dir, tmp_path):
    shifted = [StampedPose(p.stamp + 1000.0, p.T_parent_child) for p in read_tum(sim_dir / "ground_truth.tum")]
    write_tum(tmp_path / "shifted.tum", shifted)
    out = tmp_path / "out"
    result = salsa("replay", sim_dir / "bag", "--reference", tmp_path / "shifted.tum", "--stamp-reference", "sweep_start", "--out", out)
    assert result.exit_code == 2, result.output
    assert "only 0 of the 136 replayed scans have a reference pose" in result.output and "the reference spans" in result.output
    assert "max_time_diff_s" not in result.output, "the command has no such option"
    assert len(read_tum(out / "odometry.tum")) == 136 and (out / "result_bag" / "metadata.yaml").is_file()
    assert json.loads((out / "summary.json").read_text())["evaluation"] is None


def _strict_json(text):
    """json.loads that refuses NaN / Infinity, as JSON itself (RFC 8259) and most parsers do."""

    def refuse(constant):
        raise ValueError(f"{constant} is not JSON")

    return json.loads(text, parse_constant=refuse)


def test_replay_of_a_short_drive_writes_strict_json_with_null_for_the_metrics_it_cannot_compute(tmp_path):
    sim = tmp_path / "sim"
    assert salsa("simulate", "--out", sim, "--preset", "corridor", *TINY_SIM, "--set", "max_scans=12", "--workers", 1).exit_code == 0
    out = tmp_path / "replay"
    result = salsa("replay", sim / "bag", "--reference", sim / "ground_truth.tum", "--stamp-reference", "sweep_start", "--out", out)
    assert result.exit_code == 0, result.output
    evaluation = _strict_json((out / "summary.json").read_text())["evaluation"]
    assert evaluation["rpe_100m_odometry_m"] is None, "no 100 m stretch in a drive this short"
    assert evaluation["ate_odometry_m"] >= 0


def test_demo_refuses_a_bad_descriptor_before_it_simulates_the_drive(tmp_path, monkeypatch):
    from salsa_core.cli import commands

    def simulate(*args, **kwargs):
        raise AssertionError("the demo simulated its drive before checking its options")

    monkeypatch.setattr(commands, "run_simulate", simulate)
    result = salsa("demo", "--out", tmp_path / "demo", "--descriptor", "sift")
    assert result.exit_code == 2 and "descriptor = 'sift'" in result.output, result.output


def _interrupt_replay_at(monkeypatch, cloud_index):
    """Make `salsa replay` receive SIGINT as it reads the bag's cloud ``cloud_index``."""
    from salsa_core.io import rosbag

    original = rosbag.read_pointclouds

    def interrupted(*args, **kwargs):
        for index, cloud in enumerate(original(*args, **kwargs)):
            if index == cloud_index:
                os.kill(os.getpid(), signal.SIGINT)
            yield cloud

    monkeypatch.setattr(rosbag, "read_pointclouds", interrupted)


def test_replay_stopped_by_ctrl_c_writes_its_outputs_for_the_scans_so_far(sim_dir, tmp_path, monkeypatch, signals_heeded):
    _interrupt_replay_at(monkeypatch, 40)
    result = salsa("replay", sim_dir / "bag", "--reference", sim_dir / "ground_truth.tum", "--stamp-reference", "sweep_start", "--out", tmp_path)
    assert result.exit_code == 128 + signal.SIGINT, result.output
    assert "stopped early (SIGINT received)" in result.output
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["stopped"] == "SIGINT received" and summary["scans"] == 40 and summary["keyframes"] > 0
    assert len(read_tum(tmp_path / "odometry.tum")) == 40 and summary["evaluation"]["ate_corrected_m"] >= 0
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler, "the replay's handler is removed when it returns"


def test_replay_stopped_before_its_first_scan_writes_nothing(sim_dir, tmp_path, monkeypatch, signals_heeded):
    _interrupt_replay_at(monkeypatch, 0)
    result = salsa("replay", sim_dir / "bag", "--out", tmp_path / "out")
    assert result.exit_code == 128 + signal.SIGINT and "before its first scan; nothing written" in result.output
    assert not (tmp_path / "out").exists()


def test_evaluate_a_simulated_drive_with_scan_context(tmp_path):
    result = salsa("evaluate", "--sim-preset", "corridor", *TINY_SIM, "--descriptor", "scan_context", "--map-duration", 50, "--out", tmp_path)
    assert result.exit_code == 0, result.output
    assert "R@1_5m" in result.output and "Recall@k" in result.output and "| scan_context |" in result.output
    written = json.loads((tmp_path / "retrieval.json").read_text())
    (row,) = written["rows"]
    assert row["descriptor"] == "scan_context" and row["queries"] > 50 and row["R@5_20m"] > 0.5
    assert (tmp_path / "retrieval.csv").read_text().startswith("sequence,descriptor,queries,R@1_5m")
    with (tmp_path / "queries.csv").open() as handle:
        queries = list(csv.DictReader(handle))
    assert len(queries) == row["queries"]
    found = [int(q["rank_5m"]) == 0 for q in queries]
    assert np.mean(found) == pytest.approx(row["R@1_5m"])
    assert all((float(q["top1_distance_m"]) <= 5.0) == hit for q, hit in zip(queries, found))
    assert all(int(q["query_scan"]) > int(q["top1_scan"]) >= 0 for q in queries)  # map = the first 50 s
    for figure in ("recall_curve.png", "precision_recall.png"):
        assert (tmp_path / figure).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_evaluate_verify_runs_the_pipelines_verifier_on_every_query_scan(tmp_path):
    common = ["evaluate", "--sim-preset", "corridor", *TINY_SIM, "--descriptor", "scan_context", "--map-duration", 50, "--verify"]
    result = salsa(*common, "--out", tmp_path / "default")
    assert result.exit_code == 0, result.output
    assert "| scan_context verified |" in result.output and "returns for every query scan (scan_context 5)" in result.output
    written = json.loads((tmp_path / "default" / "retrieval.json").read_text())
    (verified,) = written["verified"]
    with (tmp_path / "default" / "verified.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == verified["query_scans"] == 136 - 50  # every scan after the first 50 s, revisit or not
    assert sum(float(r["nearest_map_m"]) <= 5.0 for r in rows) == verified["revisits"] == written["rows"][0]["queries"]
    # 16 x 256 beams leave fewer than icp_gates.min_correspondences (500) ICP inliers: nothing passes.
    assert verified["accepted"] == 0 and {r["first_rejection"] for r in rows} == {"min_correspondences"}

    gates = tmp_path / "gates.yaml"
    gates.write_text("icp_gates:\n  min_correspondences: 100\n")
    lowered = salsa(*common, "--config", gates, "--out", tmp_path / "lowered")
    assert lowered.exit_code == 0, lowered.output
    (verified,) = json.loads((tmp_path / "lowered" / "retrieval.json").read_text())["verified"]
    with (tmp_path / "lowered" / "verified.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    first_accepted = [r for r in rows if r["accepted_scan"] != "-1"]
    assert verified["accepted"] >= len(first_accepted) > 0  # the config's gates reach the verifier
    assert verified["wrong"] >= sum(r["wrong"] == "1" for r in first_accepted)
    assert round(verified["closed"] * verified["revisits"]) >= sum(r["wrong"] == "0" and float(r["nearest_map_m"]) <= 5.0 for r in first_accepted)


def test_evaluate_a_bag_with_its_reference_matches_the_simulation(sim_dir, tmp_path):
    direct = salsa("evaluate", "--sim-preset", "corridor", *TINY_SIM, "--descriptor", "scan_context", "--map-duration", 50, "--out", tmp_path / "sim")
    bagged = salsa("evaluate", sim_dir / "bag", "--reference", sim_dir / "ground_truth.tum", "--descriptor", "scan_context", "--map-duration", 50, "--out", tmp_path / "bag")
    assert direct.exit_code == 0, direct.output
    assert bagged.exit_code == 0, bagged.output
    rows = [json.loads((tmp_path / name / "retrieval.json").read_text())["rows"][0] for name in ("sim", "bag")]
    for key in ("queries", "R@1_5m", "MRR", "F1max"):
        assert rows[0][key] == pytest.approx(rows[1][key], abs=0.02), key


def test_train_fit_pca_and_evaluate_the_checkpoint(trained, toy_kitti, tmp_path):
    assert "trained" in trained["train_output"] and trained["checkpoint"].is_file()
    assert (trained["run"] / "train_log.csv").is_file()
    state = load_train_state(trained["pca"])
    assert state.metadata["pca"]["num_descriptors"] == 10 and state.metadata["command"].startswith("salsa train --config")
    assert "PCA" in trained["pca_output"]
    result = salsa("evaluate", toy_kitti, "--descriptor", "salsa", "--checkpoint", trained["pca"], "--map-duration", 50, "--rerank", "--out", tmp_path)
    assert result.exit_code == 0, result.output
    assert "| salsa |" in result.output and "| salsa+sgv |" in result.output and str(trained["pca"]) in result.output
    assert [r["descriptor"] for r in json.loads((tmp_path / "retrieval.json").read_text())["rows"]] == ["salsa", "salsa+sgv"]
    assert "ranking score (score times overlap)" in result.output
    by_score = tmp_path / "by_score.yaml"
    by_score.write_text("spectral_gv:\n  overlap_radius_m: null\n")
    deeper = salsa(
        "evaluate", toy_kitti, "--descriptor", "salsa", "--checkpoint", trained["pca"], "--map-duration", 50, "--rerank", "--rerank-top", 5,
        "--config", by_score, "--out", tmp_path / "top5",
    )
    assert deeper.exit_code == 0, deeper.output
    assert "| salsa+sgv@5 |" in deeper.output and "the top 5 of each query" in deeper.output
    assert "ranking score (score alone)" in deeper.output


def test_evaluate_a_held_out_sensor_every_other_sweep(tmp_path):
    result = salsa(
        "evaluate", "--sim-preset", "corridor", *TINY_SIM, "--sensor", "hdl32", "--set", "sensor.columns=256", "--set", "sensor.rate_hz=1",
        "--step", 2, "--descriptor", "scan_context", "--map-duration", 50, "--out", tmp_path,
    )
    assert result.exit_code == 0, result.output
    written = json.loads((tmp_path / "retrieval.json").read_text())
    assert written["sequence"] == "sim_corridor_hdl32" and written["scans"] == 68  # 136 sweeps, every other one


@pytest.mark.parametrize("missing", [["calib.txt"], ["poses.txt", "calib.txt"]])
def test_evaluate_a_kitti_folder_without_poses_names_the_missing_files(tmp_path, missing):
    folder = write_kitti_folder(toy_sequence(0, scans=3), tmp_path / "seq")
    for name in missing:
        (folder / name).unlink()
    result = salsa("evaluate", folder, "--descriptor", "scan_context")
    assert result.exit_code == 2, result.output
    message = " ".join(result.output.split())
    assert f"has no {' and no '.join(missing)}:" in message and "into the folder" in message and "training" not in message, message


def test_evaluate_merged_sweeps_keeps_the_scans_and_refuses_nonsense(toy_kitti, tmp_path):
    common = ("--sim-preset", "corridor", *TINY_SIM, "--step", 2, "--descriptor", "scan_context", "--map-duration", 50)
    result = salsa("evaluate", *common, "--accumulate", 3, "--out", tmp_path)
    assert result.exit_code == 0, result.output
    written = json.loads((tmp_path / "retrieval.json").read_text())
    assert written["sequence"] == "sim_corridor_merged3" and written["scans"] == 68  # the same 68 scans, each with 2 before it
    assert written["rows"][0]["queries"] > 10
    refused = salsa("evaluate", *common, "--accumulate", 0)
    assert refused.exit_code != 0 and "accumulate" in refused.output
    stepped = salsa("evaluate", toy_kitti, "--step", 2, "--accumulate", 2, "--descriptor", "scan_context")
    assert stepped.exit_code == 2 and "--sim-preset only" in stepped.output
    for top in (50, 20):  # 20 too: the protocol's depth, given explicitly, is as meaningless without --rerank
        unranked = salsa("evaluate", toy_kitti, "--rerank-top", top, "--descriptor", "scan_context")
        assert unranked.exit_code == 2 and "applies to --rerank only" in unranked.output


def test_export_weights_of_the_fitted_checkpoint(trained, toy_kitti, tmp_path):
    evaluated = salsa("evaluate", toy_kitti, "--descriptor", "salsa", "--checkpoint", trained["pca"], "--map-duration", 50, "--out", tmp_path)
    assert evaluated.exit_code == 0, evaluated.output
    result = salsa("export-weights", trained["pca"], "--out", tmp_path / "salsa.pt", "--evaluation", tmp_path / "retrieval.json")
    assert result.exit_code == 0, result.output
    assert "6 evaluation figures" in result.output
    from salsa_core.descriptor.checkpoint import load_checkpoint

    metadata = load_checkpoint(tmp_path / "salsa.pt").metadata
    assert metadata.command.startswith("salsa train --config") and " && salsa fit-pca " in metadata.command and "salsa export-weights" in metadata.command
    refused = salsa("export-weights", trained["checkpoint"], "--out", tmp_path / "x.pt")
    assert refused.exit_code == 2 and "fit-pca" in refused.output
    again = salsa("export-weights", tmp_path / "salsa.pt", "--out", tmp_path / "again.pt", "--evaluation", tmp_path / "retrieval.json")
    assert again.exit_code == 0 and "6 evaluation figures" in again.output, again.output
    assert load_checkpoint(tmp_path / "again.pt").metadata.command == metadata.command + f" && salsa export-weights {tmp_path / 'salsa.pt'} --out {tmp_path / 'again.pt'} --evaluation {tmp_path / 'retrieval.json'}"
    unevaluated = salsa("export-weights", tmp_path / "salsa.pt", "--out", tmp_path / "none.pt")
    assert unevaluated.exit_code == 2 and "--evaluation" in unevaluated.output


def test_fit_pca_refits_exported_weights_on_their_recorded_data(trained, tmp_path):
    exported = tmp_path / "salsa.pt"
    assert salsa("export-weights", trained["pca"], "--out", exported).exit_code == 0
    result = salsa("fit-pca", exported, "--out", tmp_path / "refit.pt")
    assert result.exit_code == 0 and "fitted on" in result.output, result.output
    from salsa_core.descriptor.checkpoint import load_checkpoint

    refit = load_checkpoint(tmp_path / "refit.pt").metadata
    assert refit.command.endswith(f"salsa fit-pca {exported} --out {tmp_path / 'refit.pt'}") and refit.extra["pca"]["num_descriptors"] > 0
    from dataclasses import replace

    from salsa_core.descriptor.checkpoint import save_checkpoint

    loaded = load_checkpoint(exported)
    save_checkpoint(tmp_path / "bare.pt", loaded.model, replace(loaded.metadata, extra={}))
    bare = salsa("fit-pca", tmp_path / "bare.pt", "--out", tmp_path / "x.pt")
    assert bare.exit_code == 2 and "--config" in bare.output


def test_fine_tune_from_exported_weights(trained, tmp_path):
    exported = tmp_path / "salsa.pt"
    assert salsa("export-weights", trained["pca"], "--out", exported).exit_code == 0
    result = salsa("train", "--config", trained["config"], "--out", tmp_path / "run", "--init-weights", exported)
    assert result.exit_code == 0, result.output
    state = load_train_state(tmp_path / "run" / "checkpoints" / "final.pt")
    assert state.train_config["init_weights"] == str(exported) and state.metadata["command"].endswith(f"--init-weights {exported}")
    missing = salsa("train", "--config", trained["config"], "--out", tmp_path / "run2", "--init-weights", tmp_path / "none.pt")
    assert missing.exit_code == 2 and "none.pt not found" in missing.output


def test_train_refuses_to_overwrite_a_run_without_resume(trained):
    result = salsa("train", "--config", trained["config"], "--out", trained["run"])
    assert result.exit_code == 2 and "--resume" in result.output


def test_train_with_a_time_limit_stops_with_a_resumable_checkpoint_and_says_how_to_continue(trained, tmp_path):
    run = tmp_path / "run"
    stopped = salsa("train", "--config", trained["config"], "--out", run, "--time-limit", 0)
    assert stopped.exit_code == 75, stopped.output
    assert "stopped (time limit of 0 s reached)" in stopped.output and not (run / "checkpoints" / "final.pt").exists()
    continue_line = next(line for line in stopped.output.splitlines() if line.strip().startswith("continue: "))
    command = shlex.split(continue_line.split("continue: ", 1)[1])
    assert command[:2] == ["salsa", "train"] and "--resume" in command and command[-2:] == ["--time-limit", "0"]
    finished = salsa(*command[1:-2])
    assert finished.exit_code == 0 and "trained" in finished.output, finished.output
    state = load_train_state(run / "checkpoints" / "final.pt")
    assert state.progress.step == state.metadata["total_steps"]
    written = (run / "checkpoints" / "final.pt").stat().st_mtime_ns
    again = salsa(*command[1:-2])
    assert again.exit_code == 0 and "nothing to resume" in again.output, again.output
    assert (run / "checkpoints" / "final.pt").stat().st_mtime_ns == written
    refused = salsa("train", "--config", trained["config"], "--out", tmp_path / "other", "--time-limit", -1)
    assert refused.exit_code == 2
    bad_device = salsa("train", "--config", trained["config"], "--out", tmp_path / "other", "--device", "gpu")
    assert bad_device.exit_code == 2 and "device" in bad_device.output
    if not torch.cuda.is_available():
        no_cuda = salsa("train", "--config", trained["config"], "--out", tmp_path / "other", "--device", "cuda")
        assert no_cuda.exit_code == 2 and "CUDA is not available" in no_cuda.output, no_cuda.output


def test_train_on_a_bag_with_reference(tmp_path):
    drive = toy_sequence(1)
    with BagWriter(tmp_path / "bag") as bag:
        for i in range(len(drive)):
            bag.write_pointcloud("/points", PointCloud(points=drive.load(i).astype(np.float64), stamp=float(drive.stamps[i])))
    write_tum(tmp_path / "ref.tum", [StampedPose(float(t), T) for t, T in zip(drive.stamps, drive.poses)])
    config = tmp_path / "train.yaml"
    config.write_text(yaml.safe_dump(tiny_train_config([])))
    result = salsa("train", "--config", config, "--out", tmp_path / "run", "--bag", tmp_path / "bag", "--reference", tmp_path / "ref.tum")
    assert result.exit_code == 0, result.output
    assert load_train_state(tmp_path / "run" / "checkpoints" / "final.pt").metadata["data"] == [{"name": "bag", "place": "bag", "scans": 10}]


def test_bag_options_map_onto_the_data_recipe(tmp_path):
    for folder in ("a", "b", "run1/bag", "run2/bag"):
        (tmp_path / folder).mkdir(parents=True)
    (tmp_path / "ref.tum").write_text("")
    config = tmp_path / "train.yaml"
    config.write_text(yaml.safe_dump({"data": [{"kind": "kitti", "path": "seq00"}]}))
    weak = training_config(config, [tmp_path / "a", tmp_path / "b"], topic="/os/points")
    assert [(s.kind, s.path, s.topic) for s in weak.data] == [("kitti", "seq00", "/points"), ("bag_weak", str(tmp_path / "a"), "/os/points"), ("bag_weak", str(tmp_path / "b"), "/os/points")]
    referenced = training_config(config, [tmp_path / "a"], [tmp_path / "ref.tum"])
    assert (referenced.data[1].kind, referenced.data[1].reference) == ("bag", str(tmp_path / "ref.tum"))
    same_stem = training_config(config, [tmp_path / "run1" / "bag", tmp_path / "run2" / "bag"])
    assert [s.name for s in same_stem.data[1:]] == ["run1_bag", "run2_bag"]
    with pytest.raises(ValueError, match="one reference per bag"):
        training_config(config, [tmp_path / "a", tmp_path / "b"], [tmp_path / "ref.tum"])


def test_odometry_noise_prints_each_pose_graph_sigma_per_step_and_over_a_stretch(tmp_path):
    from salsa_core.config.pose_graph import PoseGraphConfig
    from salsa_core.geometry import make_transform, yaw_matrix

    rng = np.random.default_rng(0)
    truth, odometry = [np.eye(4)], [np.eye(4)]
    for _ in range(200):
        step = make_transform(yaw_matrix(rng.normal(0.0, 0.05)), [2.0, 0.0, 0.0])
        truth.append(truth[-1] @ step)
        odometry.append(odometry[-1] @ step @ make_transform(yaw_matrix(rng.normal(0.0, 0.004)), [0.0, rng.normal(0.0, 0.05), 0.0]))
    stamps = np.arange(len(truth)) * 0.2
    write_tum(tmp_path / "gt.tum", [StampedPose(t, T) for t, T in zip(stamps, truth)])
    write_tum(tmp_path / "odom.tum", [StampedPose(t, T) for t, T in zip(stamps, odometry)])
    result = salsa("odometry-noise", tmp_path / "odom.tum", "--reference", tmp_path / "gt.tum", "--spacing", 1.99, "--drift-length", 39.99)
    assert result.exit_code == 0, result.output
    assert "199 steps of 1.99 m, 9 stretches of 39.99 m" in result.output
    table, suggested = result.output.split("pose_graph:")
    rows = {line.split()[0]: [float(v) for v in line.split()[1:]] for line in table.splitlines() if line.strip().startswith("odom_sigma_")}
    assert set(rows) == {name for name in PoseGraphConfig.model_fields if name.startswith("odom_sigma_")}
    sigmas = PoseGraphConfig(**yaml.safe_load(suggested))  # the suggestion is a valid pose_graph section
    for name, (step_rms, _, _, random_walk) in rows.items():
        assert getattr(sigmas, name) == pytest.approx(max(step_rms, random_walk, 1e-6), rel=0.05), name  # 2 digits
    assert rows["odom_sigma_rot_z_rad"][0] == pytest.approx(0.004, rel=0.2)
    assert rows["odom_sigma_trans_y_m"][0] == pytest.approx(0.05, rel=0.2)
    assert rows["odom_sigma_rot_x_rad"][0] < 1e-4 and rows["odom_sigma_trans_x_m"][0] < 1e-2
    unpaired = salsa("odometry-noise", tmp_path / "odom.tum", tmp_path / "odom.tum", "--reference", tmp_path / "gt.tum")
    assert unpaired.exit_code == 2 and "give one --reference per odometry file" in unpaired.output


def test_overrides_parse_dotted_keys_and_yaml_values():
    assert parse_overrides(["sensor.rate_hz=1", "max_scans=20", "frame_id=os"]) == {"sensor": {"rate_hz": 1}, "max_scans": 20, "frame_id": "os"}
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_overrides(["rate_hz"])


def test_evaluate_says_when_salsa_has_random_weights(toy_kitti, monkeypatch, tmp_path):
    from salsa_core.descriptor import extractor

    monkeypatch.setattr(extractor, "SHIPPED_WEIGHTS", tmp_path / "none.pt")  # as before trained weights shipped
    result = salsa("evaluate", toy_kitti, "--map-duration", 50)
    assert result.exit_code == 0, result.output
    assert "| scan_context |" in result.output and "| salsa |" in result.output and "RANDOM weights" in result.output


@pytest.mark.parametrize(
    "args, message",
    [
        (["evaluate", "no_such_bag", "--reference", "ref.tum"], "no_such_bag not found"),
        (["replay", "no_such_bag", "--out", "x"], "no_such_bag not found"),
        (["evaluate", "--sim-preset", "corridor", "--descriptor", "sift"], "'sift' is not one of"),
        (["evaluate", "--sim-preset", "nowhere"], "unknown simulation preset 'nowhere'"),
        (["evaluate", "--sim-preset", "demo", "--sensor", "hdl999"], "unknown sensor preset 'hdl999'"),
        (["evaluate", "toy_dir", "--step", "2"], "apply to --sim-preset only"),
        (["evaluate"], "give exactly one input"),
        (["simulate", "--out", "x", "--set", "sensor.bogus=1"], "bogus: unknown key"),
        (["simulate", "--out", "x", "--set", "sensor.rate_hz"], "not KEY=VALUE"),
        (["fit-pca", "no_such.pt", "--out", "x.pt"], "no_such.pt not found"),
    ],
)
def test_bad_inputs_exit_2_naming_the_problem(args, message, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = salsa(*args)
    assert result.exit_code == 2, result.output
    assert message in result.output


@pytest.mark.parametrize(
    "args, message",
    [
        (["--config", "no_such.yaml"], "config file no_such.yaml not found"),
        (["--descriptor", "salsa", "--checkpoint", "no_such.pt"], "SALSA checkpoint no_such.pt not found"),
        (["--descriptor", "scan_context", "--out", "a_file"], "--out a_file is a file"),
    ],
)
def test_evaluate_refuses_bad_options_before_it_renders_or_loads_the_scans(args, message, tmp_path, monkeypatch):
    from salsa_core.cli import commands

    def sequence(*args, **kwargs):
        raise AssertionError("the scans were rendered before the options were checked")

    monkeypatch.chdir(tmp_path)
    (tmp_path / "a_file").write_text("keep me\n")
    monkeypatch.setattr(commands, "evaluation_sequence", sequence)
    result = salsa("evaluate", "--sim-preset", "corridor", *args)
    assert result.exit_code == 2 and message in result.output, result.output
    assert (tmp_path / "a_file").read_text() == "keep me\n"


def test_replay_refuses_an_out_that_is_a_file_before_it_replays(sim_dir, tmp_path, monkeypatch):
    from salsa_core import replay

    def replayed(*args, **kwargs):
        raise AssertionError("the bag was replayed before --out was checked")

    monkeypatch.setattr(replay, "replay", replayed)
    (tmp_path / "a_file").write_text("keep me\n")
    result = salsa("replay", sim_dir / "bag", "--out", tmp_path / "a_file")
    assert result.exit_code == 2 and "is a file" in result.output, result.output
    assert (tmp_path / "a_file").read_text() == "keep me\n"


def test_bad_config_keys_exit_2_naming_the_key(tmp_path, sim_dir, toy_kitti):
    train_yaml = tmp_path / "train.yaml"
    train_yaml.write_text(yaml.safe_dump({**tiny_train_config([]), "optim": {"epochs": 1, "learning_rate": 0.1}}))
    result = salsa("train", "--config", train_yaml, "--out", tmp_path / "run")
    assert result.exit_code == 2 and "optim.learning_rate: unknown key" in result.output
    pipeline_yaml = tmp_path / "pipeline.yaml"
    pipeline_yaml.write_text("scan_context:\n  rings: 20\n")
    result = salsa("evaluate", toy_kitti, "--config", pipeline_yaml, "--descriptor", "scan_context")
    assert result.exit_code == 2 and "scan_context.rings: unknown key" in result.output
    result = salsa("evaluate", sim_dir / "bag", "--descriptor", "scan_context")
    assert result.exit_code == 2 and "needs --reference" in result.output


def test_play_help_names_every_bag_player_option():
    result = salsa("play", "--help")
    assert result.exit_code == 0, result.output
    assert "BAG" in result.output
    pytest.importorskip("rclpy")
    from salsa_ros.bag_player import _parser

    flags = [flag for action in _parser()._actions if action.dest != "help" for flag in action.option_strings]
    assert len(flags) >= 7
    for flag in flags:
        assert flag in result.output, flag


def test_play_passes_its_arguments_to_the_bag_player(tmp_path):
    pytest.importorskip("rclpy")
    drive = toy_sequence(2, scans=4)
    with BagWriter(tmp_path / "bag") as bag:
        for i in range(len(drive)):
            bag.write_pointcloud("/points", PointCloud(points=drive.load(i).astype(np.float64), stamp=float(drive.stamps[i])))
    # 4 clouds 10 s apart at 1000x: about 30 ms of playback, nobody listening
    result = salsa("play", tmp_path / "bag", "--rate", "1000", "--out-topic", "/cli_test_points")
    assert result.exit_code == 0, result.output
    result = salsa("play", tmp_path / "bag", "--topic", "/nothing")
    assert result.exit_code == 2 and "no PointCloud2 topic '/nothing'" in result.output


def test_play_checks_the_bag_before_starting_ros(tmp_path):
    pytest.importorskip("rclpy")
    result = salsa("play", tmp_path / "missing_bag", "--rate", "2")
    assert result.exit_code == 2 and "missing_bag not found" in result.output


def test_play_without_rclpy_says_what_to_install(monkeypatch, tmp_path):
    import salsa_ros

    monkeypatch.setitem(sys.modules, "rclpy", None)  # import rclpy -> ImportError
    monkeypatch.delitem(sys.modules, "salsa_ros.bag_player", raising=False)
    monkeypatch.delattr(salsa_ros, "bag_player", raising=False)
    result = salsa("play", tmp_path / "bag")
    assert result.exit_code == 2 and "ros-jazzy-rclpy" in result.output and "rclpy" in result.output
