"""The data recipe: KITTI-format folders and bags with a reference trajectory become training sets."""

import numpy as np
import pytest

from salsa_core.config.train import TrainConfig
from salsa_core.io.rosbag import BagWriter
from salsa_core.io.trajectory import StampedPose, write_tum
from salsa_core.train.bag_data import reference_bag_sequence
from salsa_core.train.checkpoint import load_train_state
from salsa_core.train.sources import build_training_set, effective_config, run_training
from salsa_core.train.toy import toy_sequence, write_kitti_folder
from salsa_core.types import PointCloud

TINY = {"channels": [16, 16], "head_dim": 8, "block_reps": 1, "num_tokens": 16, "fuser_depth": 1, "mixer_tokens": 8, "mixer_channels": 4, "local_dim": 8, "pca_dim": 6, "drop_path_rate": 0.0}


def test_kitti_folder_trains_through_the_recipe(tmp_path):
    drive = toy_sequence(0)
    write_kitti_folder(drive, tmp_path / "seq")
    config = TrainConfig.model_validate(
        {
            "progress": False,
            "model": TINY,
            "data": [{"kind": "kitti", "path": str(tmp_path / "seq"), "name": "toy"}],
            "preprocess": {"ground_height_m": None},
            "triplets": {"positive_radius_m": 3.0, "negative_radius_m": 8.0, "negatives_per_subset": 8, "mining_margin": 4.0},
            "loss": {"max_positive_pairs": 64, "hard_negative_samples": 64},
            "optim": {"epochs": 1, "batch_size": 5},
        }
    )
    training_set = build_training_set(config)
    np.testing.assert_allclose(training_set.poses, drive.poses, atol=1e-9)
    np.testing.assert_array_equal(training_set.load(3), drive.load(3))
    result = run_training(config, tmp_path / "run", command="salsa train --config x.yaml")
    metadata = load_train_state(result.checkpoint).metadata
    assert metadata["command"] == "salsa train --config x.yaml" and metadata["data"] == [{"name": "toy", "place": "toy", "scans": 10}]
    assert result.trained_steps > 0


def test_bag_with_reference_gets_interpolated_poses(tmp_path):
    drive = toy_sequence(1, scans=6)
    with BagWriter(tmp_path / "bag") as bag:
        for i in range(len(drive)):
            bag.write_pointcloud("/points", PointCloud(points=drive.load(i).astype(np.float64), stamp=float(drive.stamps[i]) + 5.0))
    write_tum(tmp_path / "ref.tum", [StampedPose(float(t), T) for t, T in zip(drive.stamps, drive.poses)])
    sequence = reference_bag_sequence(tmp_path / "bag", tmp_path / "ref.tum", name="bagged")
    # the last cloud lies 5 s after the reference ends and is dropped; the others sit midway
    assert len(sequence) == 5
    np.testing.assert_allclose(sequence.poses[0, :3, 3], 0.5 * (drive.poses[0, :3, 3] + drive.poses[1, :3, 3]), atol=1e-6)
    np.testing.assert_allclose(sequence.load(0), drive.load(0), atol=1e-6)


def test_weak_sources_switch_the_triplet_rules():
    config = TrainConfig.model_validate({"data": [{"kind": "bag_weak", "path": "my_bag"}], "weak_positive_window_s": 5.0})
    rules = effective_config(config).triplets
    assert (rules.max_positive_time_gap_s, rules.max_negative_time_gap_s, rules.self_positive) == (5.0, 60.0, True)
    assert effective_config(TrainConfig()).triplets == TrainConfig().triplets


def test_empty_recipe_is_refused():
    with pytest.raises(ValueError, match="lists no data"):
        build_training_set(TrainConfig())


def test_simulated_source_renders_every_step_th_sweep_of_its_world():
    config = TrainConfig.model_validate(
        {"data": [{"kind": "sim", "preset": "demo", "seed": 7, "sensor": "hdl32", "step": 3, "overrides": {"max_scans": 7, "sensor": {"columns": 256}}}]}
    )
    (sequence,) = build_training_set(config).sequences
    assert len(sequence) == 3 and sequence.name == "sim_demo_hdl32_seed7" and sequence.place == "sim_city_world7"
    np.testing.assert_allclose(np.diff(sequence.stamps), 0.3, atol=1e-5)  # 10 Hz sweeps, every third
    from salsa_core.train.sim_data import simulation_for

    simulation = simulation_for("demo", 7, "hdl32", {"max_scans": 7, "sensor": {"columns": 256}})
    assert simulation.sensor.beams == 32 and simulation.sensor.columns == 256 and simulation.world_seed == simulation.noise_seed == 7
    assert sequence.load(1).shape[1] == 3 and len(sequence.load(1)) > 1000


def test_accumulated_source_merges_each_kept_sweep_with_the_ones_before_it():
    source = {"kind": "sim", "preset": "demo", "seed": 7, "sensor": "livox_avia", "step": 3, "overrides": {"max_scans": 7, "sensor": {"points_per_scan": 2000}}}
    (single,) = build_training_set(TrainConfig.model_validate({"data": [source]})).sequences
    (merged,) = build_training_set(TrainConfig.model_validate({"data": [{**source, "accumulate": 3}]})).sequences
    assert merged.name == "sim_demo_livox_avia_seed7_merged3" and merged.place == single.place
    np.testing.assert_allclose(merged.stamps, single.stamps)
    np.testing.assert_allclose(merged.poses, single.poses)
    assert len(merged.load(0)) == len(single.load(0))  # the first sweep has none before it
    newest = single.load(2)
    assert len(merged.load(2)) > 2 * len(newest)
    np.testing.assert_allclose(merged.load(2)[-len(newest):], newest, atol=1e-4)  # its own sweep, untouched, last


def test_render_workers_give_the_same_training_set(monkeypatch):
    from salsa_core.sim import render_pool

    monkeypatch.setattr(render_pool, "MIN_SCANS_PER_WORKER", 1)
    sources = [
        {"kind": "sim", "preset": "demo", "seed": seed, "sensor": "vlp16", "step": 2, "overrides": {"max_scans": 6, "sensor": {"columns": 256}}}
        for seed in (7, 8)
    ]
    one, pooled = (build_training_set(TrainConfig.model_validate({"data": sources, "render_workers": n})) for n in (1, 2))
    assert len(one) == len(pooled) == 6
    for index in range(len(one)):
        np.testing.assert_array_equal(one.load(index), pooled.load(index))
    np.testing.assert_array_equal(one.poses, pooled.poses)


def test_simulated_source_takes_no_path_and_others_need_one():
    with pytest.raises(ValueError, match="takes no path"):
        TrainConfig.model_validate({"data": [{"kind": "sim", "path": "x"}]})
    with pytest.raises(ValueError, match="give the path"):
        TrainConfig.model_validate({"data": [{"kind": "kitti"}]})


def _keyframe_folder(root, drive, poses_name="optimized_poses.txt", scan_name="{:06d}.pcd"):
    from salsa_core.io.pcd import write_pcd
    from salsa_core.io.trajectory import write_kitti_poses

    for i in range(len(drive)):
        write_pcd(root / "Scans" / scan_name.format(i), PointCloud(points=drive.load(i).astype(np.float64), stamp=float(drive.stamps[i])))
    write_kitti_poses(root / poses_name, drive.poses)
    (root / "times.txt").write_text("".join(f"{t:.6f}\n" for t in drive.stamps))
    return root


def test_keyframe_folder_reads_scans_poses_and_times(tmp_path):
    from salsa_core.train.datasets import PcdFolderSequence

    drive = toy_sequence(0, scans=5)
    folder = _keyframe_folder(tmp_path / "hku", drive)
    assert PcdFolderSequence.is_folder(folder) and not PcdFolderSequence.is_folder(tmp_path)
    sequence = PcdFolderSequence(folder)
    assert len(sequence) == len(drive) >= 4 and sequence.name == "hku"
    np.testing.assert_allclose(sequence.poses, drive.poses, atol=1e-6)
    np.testing.assert_allclose(sequence.load(3), drive.load(3), atol=1e-6)
    (folder / "times.txt").write_text("0.0\n1.0\n")
    with pytest.raises(ValueError, match=f"{len(drive)} scans, {len(drive)} poses in optimized_poses.txt and 2 times"):
        PcdFolderSequence(folder)


def test_keyframe_folder_scans_named_by_unpadded_numbers_pair_with_their_pose_lines(tmp_path):
    """0.pcd .. 11.pcd: as text 10.pcd and 11.pcd would come before 2.pcd and take lines 2 and 3."""
    from salsa_core.train.datasets import PcdFolderSequence

    drive = toy_sequence(0, scans=12)
    sequence = PcdFolderSequence(_keyframe_folder(tmp_path / "unpadded", drive, scan_name="{}.pcd"))
    for index in (2, 10, 11):
        np.testing.assert_allclose(sequence.load(index), drive.load(index), atol=1e-6)
