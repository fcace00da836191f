"""Exporting a PCA-fitted training state as the float16 model checkpoint the pipeline loads."""

import json

import torch

import numpy as np
import pytest

from salsa_core.config.salsa import SalsaConfig
from salsa_core.config.train import TrainConfig
from salsa_core.descriptor.checkpoint import STORED_DTYPES, CheckpointError, load_checkpoint
from salsa_core.descriptor.extractor import DescriptorExtractor
from salsa_core.train.checkpoint import TrainProgress, TrainState, TrainStateError, model_config_of, save_train_state
from salsa_core.train.datasets import TrainingSet
from salsa_core.train.export import evaluation_figures, export_weights
from salsa_core.train.pca import fit_pca
from salsa_core.train.toy import toy_sequence
from salsa_core.train.trainer import build_training_model

TINY = {"channels": [16, 16], "head_dim": 8, "block_reps": 1, "num_tokens": 16, "fuser_depth": 1, "mixer_tokens": 8, "mixer_channels": 4, "local_dim": 8, "pca_dim": 6}
PREPROCESS = {"ground_height_m": None, "crop_radius_m": 12.0, "max_voxels": 300}


@pytest.fixture
def fitted(tmp_path):
    config = TrainConfig.model_validate({"model": TINY, "preprocess": PREPROCESS, "seed": 3})
    model = build_training_model(config)
    metadata = {"command": "salsa train --config x.yaml --out run", "data": [{"name": "toy0", "place": "toy0", "scans": 8}]}
    state = TrainState(model.state_dict(), model_config_of(model), {}, {}, TrainProgress(), config.model_dump(mode="json"), metadata)
    trained = save_train_state(tmp_path / "trained.pt", state)
    training_set = TrainingSet([toy_sequence(0, scans=8), toy_sequence(1, scans=8)])
    return fit_pca(trained, training_set, tmp_path / "pca.pt", batch_size=8, command="salsa fit-pca trained.pt --out pca.pt").checkpoint, trained


def _retrieval_json(folder, value, sequence="sim_seed7"):
    """A retrieval.json of set ``folder.name`` (salsa evaluate --out FOLDER)."""
    rows = [{"sequence": sequence, "descriptor": "salsa", "R@1_5m": value, "MRR": value + 1.0, "queries": 10}]
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "retrieval.json").write_text(json.dumps({"sequence": sequence, "rows": rows}))
    return folder / "retrieval.json"


def test_export_writes_half_precision_weights_with_the_recipe_and_figures(fitted, tmp_path):
    pca_state, _ = fitted
    out = export_weights(pca_state, tmp_path / "salsa.pt", [_retrieval_json(tmp_path / "held_out", 91.5)], command="salsa export-weights")
    loaded = load_checkpoint(out)
    meta = loaded.metadata
    assert meta.pca_fitted and meta.evaluation == {"held_out/salsa/R@1_5m": 91.5, "held_out/salsa/MRR": 92.5}
    assert "toy0 (8 scans)" in meta.trained_on and "seed 3" in meta.trained_on
    assert meta.command == "salsa train --config x.yaml --out run && salsa fit-pca trained.pt --out pca.pt && salsa export-weights"
    assert meta.preprocess["crop_radius_m"] == 12.0 and meta.preprocess["max_voxels"] == 300
    assert meta.extra["weights_dtype"] == STORED_DTYPES


    stored = torch.load(out, weights_only=True)["state_dict"]
    assert {key: value.dtype for key, value in stored.items() if key.startswith("pca.")} == {"pca.weight": torch.float32, "pca.bias": torch.float32}
    assert {value.dtype for key, value in stored.items() if value.is_floating_point() and not key.startswith("pca.")} == {torch.float16}


def test_exported_weights_give_nearly_the_float32_descriptors_with_the_training_preprocessing(fitted, tmp_path):
    pca_state, _ = fitted
    out = export_weights(pca_state, tmp_path / "salsa.pt")
    full, half = DescriptorExtractor(SalsaConfig(checkpoint=str(pca_state))), DescriptorExtractor(SalsaConfig(checkpoint=str(out)))
    assert half.preprocessing.crop_radius_m == 12.0 and half.preprocessing.max_voxels == 300 and half.preprocessing.ground_height_m is None
    assert full.metadata.pca_fitted and "toy0 (8 scans)" in full.metadata.trained_on  # a training state read directly
    points = toy_sequence(2, scans=4).load(0)
    a, b = full.compute(points), half.compute(points)
    assert len(a.keypoints) <= 300 and np.linalg.norm(a.keypoints, axis=1).max() <= 12.0
    assert float(a.global_descriptor @ b.global_descriptor) > 0.99
    own = DescriptorExtractor(SalsaConfig(checkpoint=str(out), preprocess_from_checkpoint=False))
    assert own.preprocessing.crop_radius_m is None and own.preprocessing.max_voxels is None


def test_export_refuses_a_state_without_a_fitted_pca(fitted, tmp_path):
    _, trained = fitted
    with pytest.raises(TrainStateError, match="fit-pca"):
        export_weights(trained, tmp_path / "salsa.pt")


def test_exported_weights_take_newer_figures_and_keep_everything_else(fitted, tmp_path):
    pca_state, _ = fitted
    first = export_weights(pca_state, tmp_path / "salsa.pt", [_retrieval_json(tmp_path / "old" / "held_out", 50.0)], command="salsa export-weights")
    again = export_weights(first, tmp_path / "again.pt", [_retrieval_json(tmp_path / "new" / "held_out", 97.0)], command="salsa export-weights salsa.pt")
    before, after = load_checkpoint(first).metadata, load_checkpoint(again).metadata
    assert after.evaluation == {"held_out/salsa/R@1_5m": 97.0, "held_out/salsa/MRR": 98.0}
    assert after.command == before.command + " && salsa export-weights salsa.pt"
    assert (after.trained_on, after.preprocess, after.created, after.source) == (before.trained_on, before.preprocess, before.created, before.source)
    assert after.extra["evaluated"] and {k: v for k, v in after.extra.items() if k != "evaluated"} == before.extra
    old, new = torch.load(first, weights_only=True)["state_dict"], torch.load(again, weights_only=True)["state_dict"]
    assert old.keys() == new.keys() and all(torch.equal(old[key], new[key]) for key in old)  # float16 (float32 PCA) -> float32 -> float16 is exact
    with pytest.raises(ValueError, match="--evaluation"):
        export_weights(first, tmp_path / "none.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(TrainStateError, match="neither"):
        export_weights(tmp_path / "junk.pt", tmp_path / "junk_out.pt", [tmp_path / "new" / "held_out" / "retrieval.json"])


def test_runs_of_one_sequence_with_other_options_keep_their_own_figures(fitted, tmp_path):
    pca_state, _ = fitted
    single = _retrieval_json(tmp_path / "hku2", 60.0, sequence="hku2")
    merged = _retrieval_json(tmp_path / "hku2_merged4", 67.0, sequence="hku2_merged4")
    livox = _retrieval_json(tmp_path / "hku2_merged4_livox_config", 77.0, sequence="hku2_merged4")
    figures = load_checkpoint(export_weights(pca_state, tmp_path / "salsa.pt", [single, merged, livox])).metadata.evaluation
    assert {key: value for key, value in figures.items() if key.endswith("R@1_5m")} == {
        "hku2/salsa/R@1_5m": 60.0, "hku2_merged4/salsa/R@1_5m": 67.0, "hku2_merged4_livox_config/salsa/R@1_5m": 77.0
    }
    with pytest.raises(ValueError, match="own --out folder"):
        export_weights(pca_state, tmp_path / "x.pt", [single, _retrieval_json(tmp_path / "other" / "hku2", 1.0)])


def test_evaluation_figures_refuse_other_json(tmp_path):
    (tmp_path / "x.json").write_text("{}")
    with pytest.raises(ValueError, match="not a retrieval.json"):
        evaluation_figures(tmp_path / "x.json")
    with pytest.raises(FileNotFoundError):
        evaluation_figures(tmp_path / "missing.json")


def test_training_can_start_from_exported_weights(fitted, tmp_path):
    """Fine-tuning: init_weights loads a model checkpoint (float16 widened) into the new run's model;
    another architecture is refused with the mismatched keys named."""
    pca_state, _ = fitted
    exported = export_weights(pca_state, tmp_path / "salsa.pt")
    start = build_training_model(TrainConfig.model_validate({"model": TINY, "init_weights": str(exported), "seed": 9}))
    reference = load_checkpoint(exported).model.state_dict()
    for key, value in start.state_dict().items():
        assert torch.equal(value, reference[key]), key
    with pytest.raises(CheckpointError, match="shape mismatches"):
        build_training_model(TrainConfig.model_validate({"model": {**TINY, "local_dim": 4}, "init_weights": str(exported)}))


def _fine_tuned_state(tmp_path, start, stage="stage2", data="toy1"):
    """A PCA-fitted state of a run whose config starts from ``start`` (its weights are not trained
    further here); returns (the PCA-fitted state, the trained state before the PCA)."""
    config = TrainConfig.model_validate({"model": TINY, "preprocess": PREPROCESS, "seed": 4, "init_weights": str(start)})
    model = build_training_model(config)
    metadata = {"command": f"salsa train --config {stage}.yaml --out {stage}", "data": [{"name": data, "place": data, "scans": 8}]}
    state = TrainState(model.state_dict(), model_config_of(model), {}, {}, TrainProgress(), config.model_dump(mode="json"), metadata)
    trained = save_train_state(tmp_path / f"{stage}.pt", state)
    training_set = TrainingSet([toy_sequence(1, scans=8), toy_sequence(2, scans=8)])
    pca = fit_pca(trained, training_set, tmp_path / f"{stage}_pca.pt", batch_size=8, command=f"salsa fit-pca {stage}.pt --out {stage}_pca.pt")
    return pca.checkpoint, trained


def test_export_of_a_fine_tuned_run_records_the_weights_it_started_from(fitted, tmp_path):
    _, stage1 = fitted
    stage2, _ = _fine_tuned_state(tmp_path, stage1)
    meta = load_checkpoint(export_weights(stage2, tmp_path / "salsa.pt", command="salsa export-weights")).metadata
    assert "toy1 (8 scans)" in meta.trained_on and f"starting from {stage1}" in meta.trained_on and "toy0 (8 scans)" in meta.trained_on
    assert meta.command == (
        "salsa train --config x.yaml --out run && salsa train --config stage2.yaml --out stage2 && "
        "salsa fit-pca stage2.pt --out stage2_pca.pt && salsa export-weights"
    )
    stage1.unlink()
    with pytest.raises(TrainStateError, match="starting from"):
        export_weights(stage2, tmp_path / "again.pt")


def test_export_follows_a_chain_of_fine_tuning_runs_to_the_first(fitted, tmp_path):
    """Stage 3 from stage 2's trained state, itself from stage 1's: every recipe and command, in
    order; a chain that starts from an exported checkpoint ends with that file's own lineage."""
    _, stage1 = fitted
    _, stage2 = _fine_tuned_state(tmp_path, stage1)
    stage3, _ = _fine_tuned_state(tmp_path, stage2, stage="stage3", data="toy2")
    meta = load_checkpoint(export_weights(stage3, tmp_path / "salsa.pt", command="salsa export-weights")).metadata
    parts = meta.trained_on.split("; starting from ")
    assert len(parts) == 3 and parts[0].startswith("toy2 (8 scans)")
    assert parts[1].startswith(f"{stage2} (toy1 (8 scans)") and parts[2].startswith(f"{stage1} (toy0 (8 scans)")
    assert meta.command == (
        "salsa train --config x.yaml --out run && salsa train --config stage2.yaml --out stage2 && "
        "salsa train --config stage3.yaml --out stage3 && salsa fit-pca stage3.pt --out stage3_pca.pt && salsa export-weights"
    )
    assert [c["init_weights"] for c in meta.extra["earlier_train_configs"]] == [None, str(stage1)]
    assert meta.extra["train_config"]["init_weights"] == str(stage2)
    exported = tmp_path / "salsa.pt"
    stage4, _ = _fine_tuned_state(tmp_path, exported, stage="stage4", data="toy3")
    meta4 = load_checkpoint(export_weights(stage4, tmp_path / "salsa4.pt")).metadata
    assert meta4.trained_on.startswith("toy3 (8 scans)") and f"starting from {exported} ({meta.trained_on})" in meta4.trained_on
    assert meta4.command.startswith(meta.command + " && salsa train --config stage4.yaml")
    assert meta4.extra["earlier_train_configs"] == [*meta.extra["earlier_train_configs"], meta.extra["train_config"]]


def test_verified_loop_figures_are_read_with_the_retrieval_ones(tmp_path):
    results = _retrieval_json(tmp_path / "world101", 90.0)
    data = json.loads(results.read_text())
    data["verified"] = [{"sequence": "w", "descriptor": "salsa verified", "query_scans": 300, "revisits": 159, "closed": 0.95, "accepted": 151, "wrong": 0,
                         "pose_error_median_m": 0.05, "pose_error_median_deg": 0.1}]
    results.write_text(json.dumps(data))
    figures = evaluation_figures(results)
    assert figures["world101/salsa verified/closed"] == 0.95 and figures["world101/salsa verified/wrong"] == 0.0
    assert figures["world101/salsa verified/revisits"] == 159.0 and figures["world101/salsa verified/accepted"] == 151.0
    assert "world101/salsa/R@1_5m" in figures
