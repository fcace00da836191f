"""PCA whitening fitted on training descriptors, stored in the checkpoint, reproduced exactly on reload."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from salsa_core.config.train import TrainConfig
from salsa_core.descriptor.model import SalsaModel, SalsaModelConfig, VoxelBatch
from salsa_core.descriptor.checkpoint import STORED_DTYPES
from salsa_core.train.batches import prepare_cloud
from salsa_core.train.checkpoint import TrainProgress, TrainState, load_train_state, model_config_of, save_train_state
from salsa_core.train.datasets import ArraySequence, TrainingSet
from salsa_core.train.frame_descriptors import describe_frames
from salsa_core.train.pca import fit_pca
from salsa_core.train.toy import toy_sequence
from salsa_core.train.trainer import build_training_model

TINY = {"channels": [16, 16], "head_dim": 8, "block_reps": 1, "num_tokens": 16, "fuser_depth": 1, "mixer_tokens": 8, "mixer_channels": 4, "local_dim": 8, "pca_dim": 6}


@pytest.fixture
def setup(tmp_path):
    config = TrainConfig.model_validate({"model": TINY, "preprocess": {"ground_height_m": None}})
    model = build_training_model(config)
    state = TrainState(model.state_dict(), model_config_of(model), {}, {}, TrainProgress(), config.model_dump(mode="json"), {"note": "x"})
    path = save_train_state(tmp_path / "trained.pt", state)
    return config, model, path, TrainingSet([toy_sequence(0, scans=8), toy_sequence(1, scans=8)])


def test_fit_pca_whitens_the_training_descriptors_and_round_trips(setup, tmp_path):
    config, _, path, training_set = setup
    fit = fit_pca(path, training_set, tmp_path / "pca.pt", batch_size=8)
    assert (fit.num_descriptors, fit.in_dim, fit.out_dim) == (16, 32, 6)

    state = load_train_state(fit.checkpoint)
    assert state.metadata["note"] == "x" and state.metadata["pca"]["num_descriptors"] == 16
    model = SalsaModel(SalsaModelConfig.from_dict(state.model_config))
    model.load_state_dict(state.model_state)
    raw = describe_frames(model, training_set, np.arange(16), config.preprocess, 8)
    projected = F.linear(torch.from_numpy(raw).double(), model.pca.weight.double(), model.pca.bias.double()).numpy()
    np.testing.assert_allclose(projected.mean(axis=0), 0.0, atol=1e-4)
    np.testing.assert_allclose(np.cov(projected.T), np.eye(6), atol=1e-3)

    again = SalsaModel(SalsaModelConfig.from_dict(load_train_state(fit.checkpoint).model_config))
    again.load_state_dict(load_train_state(fit.checkpoint).model_state)
    batch = VoxelBatch.from_clouds([prepare_cloud(training_set.load(i), config.preprocess) for i in range(3)])
    model.eval(), again.eval()
    with torch.no_grad():
        first, second = model(batch), again(batch)
    assert torch.equal(first.global_descriptor, second.global_descriptor)
    assert torch.equal(first.local_features, second.local_features)


def test_fit_pca_needs_more_frames_than_dimensions(setup, tmp_path):
    _, _, path, _ = setup
    with pytest.raises(ValueError, match="needs more than 6 frames"):
        fit_pca(path, TrainingSet([toy_sequence(0, scans=6)]), tmp_path / "pca.pt")


def test_fit_pca_refits_model_weights_on_new_data(setup, tmp_path):
    """Model weights (e.g. the shipped ones) refitted on other data: only the whitening changes,
    the record is kept and extended, figures measured with the old whitening are dropped."""
    from salsa_core.descriptor.checkpoint import CheckpointMetadata, load_checkpoint, save_checkpoint

    config, model, _, training_set = setup
    model.pca.fit(describe_frames(model, training_set, np.arange(16), config.preprocess, 8))
    metadata = CheckpointMetadata(trained_on="toy", command="salsa train", evaluation={"toy/salsa/R@1_5m": 0.5}, pca_fitted=True,
                                  preprocess=config.preprocess.model_dump(), extra={"weights_dtype": "float16"})
    weights = save_checkpoint(tmp_path / "salsa.pt", model.half(), metadata)
    other = TrainingSet([toy_sequence(2, scans=8), toy_sequence(3, scans=8)])
    fit = fit_pca(weights, other, tmp_path / "refit.pt", batch_size=8, command="salsa fit-pca salsa.pt")
    before, after = torch.load(weights, weights_only=True), torch.load(fit.checkpoint, weights_only=True)
    assert after["format"] == before["format"] and fit.num_descriptors == 16
    assert {v.dtype for k, v in after["state_dict"].items() if v.is_floating_point() and k not in ("pca.weight", "pca.bias")} == {torch.float16}
    assert after["state_dict"]["pca.weight"].dtype == torch.float32 and after["metadata"]["extra"]["weights_dtype"] == STORED_DTYPES
    pca_keys = {"pca.weight", "pca.bias"}
    assert all(torch.equal(before["state_dict"][k], after["state_dict"][k]) for k in before["state_dict"] if k not in pca_keys)
    assert not torch.equal(before["state_dict"]["pca.weight"], after["state_dict"]["pca.weight"])
    refit = load_checkpoint(fit.checkpoint)
    assert refit.metadata.command == "salsa train && salsa fit-pca salsa.pt" and refit.metadata.evaluation == {}
    assert refit.metadata.trained_on == "toy" and refit.metadata.extra["pca"]["num_descriptors"] == 16
    raw = describe_frames(refit.model, other, np.arange(16), config.preprocess, 8)
    projected = F.linear(torch.from_numpy(raw).double(), refit.model.pca.weight.double(), refit.model.pca.bias.double()).numpy()
    np.testing.assert_allclose(np.cov(projected.T), np.eye(6), atol=0.05)  # whitened on the new data
    (tmp_path / "junk.pt").write_bytes(b"no")
    with pytest.raises(ValueError, match="neither"):
        fit_pca(tmp_path / "junk.pt", other, tmp_path / "x.pt")


def test_whitening_pairs_are_revisits_within_the_radius():
    """toy_sequence(scans=8): scan k revisits scan 7 - k, 10 s apart per scan; scans 3 and 4 lie 0.7 m
    apart but only 10 s, so with a 30 s gap each sequence gives 3 pairs; a second drive of the
    same place pairs with the first at any time."""
    from salsa_core.config.train import WhiteningConfig
    from salsa_core.train.pca import whitening_pairs

    one, other = toy_sequence(0, scans=8), toy_sequence(1, scans=8)
    pairs = whitening_pairs(TrainingSet([one, other]), np.arange(16), WhiteningConfig(pair_radius_m=4.0, min_pair_time_gap_s=30.0))
    assert sorted(map(tuple, np.sort(pairs, axis=1))) == [(0, 7), (1, 6), (2, 5), (8, 15), (9, 14), (10, 13)]
    assert len(whitening_pairs(TrainingSet([one, other]), np.arange(16), WhiteningConfig(min_pair_time_gap_s=0.0))) == 8
    again = ArraySequence("toy0_again", one.place, [one.load(i) for i in range(8)], one.poses, one.stamps)
    same_place = whitening_pairs(TrainingSet([one, again]), np.arange(16), WhiteningConfig(min_pair_time_gap_s=1e5))
    assert (0, 8) in set(map(tuple, np.sort(same_place, axis=1)))  # scan 0 of both drives, the same pose
    subset = whitening_pairs(TrainingSet([one]), np.array([1, 5, 6]), WhiteningConfig())
    assert sorted(map(tuple, np.sort(subset, axis=1))) == [(0, 2)]  # rows into the frames given


def test_fit_pca_learned_records_its_pairs_and_refuses_data_without_revisits(setup, tmp_path):
    from salsa_core.config.train import WhiteningConfig

    _, _, path, training_set = setup
    fit = fit_pca(path, training_set, tmp_path / "pca.pt", batch_size=8, whitening=WhiteningConfig(method="learned"))
    assert (fit.method, fit.num_pairs) == ("learned", 6)
    record = load_train_state(fit.checkpoint).metadata["pca"]
    assert (record["method"], record["num_pairs"], record["num_descriptors"]) == ("learned", 6, 16)
    with pytest.raises(ValueError, match="no two frames of one place"):
        fit_pca(path, training_set, tmp_path / "none.pt", batch_size=8, whitening=WhiteningConfig(method="learned", min_pair_time_gap_s=1e5))
