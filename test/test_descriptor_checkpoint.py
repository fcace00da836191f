"""SALSA checkpoints: round trip, metadata, refusal of mismatched or foreign files."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from salsa_core.config.salsa import SalsaConfig
from salsa_core.descriptor.checkpoint import (
    CheckpointError,
    CheckpointMetadata,
    load_checkpoint,
    save_checkpoint,
    to_stored_precision,
)
from salsa_core.descriptor.extractor import DescriptorExtractor
from salsa_core.descriptor.model import SalsaModelConfig, VoxelBatch, build_model
from salsa_core.descriptor.preprocess import EmptyCloudError, voxelize

SMALL = SalsaModelConfig(channels=(16, 32), head_dim=8, block_reps=1, num_tokens=32, mixer_tokens=8, pca_dim=16)


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _scan(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform([-15.0, -15.0, -1.4], [15.0, 15.0, 3.0], size=(1500, 3)).astype(np.float32)


def test_round_trip_reproduces_weights_outputs_and_metadata(tmp_path):
    model = build_model(SMALL, seed=5).eval()
    metadata = CheckpointMetadata(trained_on="toy", command="salsa train --toy", evaluation={"recall@1": 0.5}, pca_fitted=True, extra={"epochs": 3})
    path = save_checkpoint(tmp_path / "model.pt", model, metadata)
    loaded = load_checkpoint(path)
    assert loaded.model.config == SMALL
    assert loaded.metadata.trained_on == "toy" and loaded.metadata.evaluation == {"recall@1": 0.5}
    assert loaded.metadata.pca_fitted and loaded.metadata.extra == {"epochs": 3} and loaded.metadata.created
    assert not loaded.model.training
    batch = VoxelBatch.from_clouds([voxelize(_scan())])
    with torch.inference_mode():
        torch.testing.assert_close(loaded.model(batch).global_descriptor, model(batch).global_descriptor, rtol=0, atol=0)
    payload = torch.load(path, weights_only=True)  # plain types and tensors only
    assert payload["format"] == "salsa-model" and "pca.weight" in payload["state_dict"]


def test_stored_precision_keeps_a_whitening_of_close_descriptors(tmp_path):
    """Trained raw descriptors differ little (unit vectors about 1e-4 apart), so the whitening's
    weights are large and its bias nearly cancels them: float16 would round the differences
    away; the stored file keeps the PCA in float32 and the network in float16."""
    model = build_model(SMALL, seed=5).eval()
    rng = np.random.default_rng(0)
    in_dim = model.pca.weight.shape[1]
    centre = rng.normal(size=in_dim)
    raw = centre / np.linalg.norm(centre) + rng.normal(scale=1e-4, size=(200, in_dim))
    model.pca.fit(raw)
    x = torch.from_numpy(raw[:20]).float()
    with torch.inference_mode():
        wanted = model.pca(x)
        rounded = F.normalize(F.linear(x, model.pca.weight.half().float(), model.pca.bias.half().float()), dim=1)
    path = save_checkpoint(tmp_path / "model.pt", to_stored_precision(model), CheckpointMetadata(pca_fitted=True))
    stored = torch.load(path, weights_only=True)["state_dict"]
    assert stored["pca.weight"].dtype == stored["pca.bias"].dtype == torch.float32
    assert {v.dtype for k, v in stored.items() if v.is_floating_point() and not k.startswith("pca.")} == {torch.float16}
    with torch.inference_mode():
        got = load_checkpoint(path).model.pca(x)
    assert float((got * wanted).sum(dim=1).min()) > 0.9999
    assert float((rounded * wanted).sum(dim=1).min()) < 0.99  # what a float16 whitening would give


def test_mismatched_weights_name_the_keys(tmp_path):
    model = build_model(SMALL)
    path = save_checkpoint(tmp_path / "model.pt", model, CheckpointMetadata())
    payload = torch.load(path, weights_only=True)
    state = payload["state_dict"]
    del state["backbone.head.bias"]
    state["backbone.extra_layer.weight"] = torch.zeros(3)
    state["aggregator.pooling.queries"] = torch.zeros(7, 16)
    torch.save(payload, path)
    with pytest.raises(CheckpointError) as error:
        load_checkpoint(path)
    message = str(error.value)
    assert "missing keys (1): backbone.head.bias" in message
    assert "unexpected keys (1): backbone.extra_layer.weight" in message
    assert "aggregator.pooling.queries: file (7, 16) vs model (32, 16)" in message


def test_foreign_files_and_missing_files_are_refused(tmp_path):
    foreign = tmp_path / "state_dict.pth"
    torch.save(build_model(SMALL).state_dict(), foreign)  # a bare state dict, like upstream's release
    with pytest.raises(CheckpointError, match="convert_upstream"):
        load_checkpoint(foreign)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match="cannot be read"):
        load_checkpoint(garbage)
    with pytest.raises(FileNotFoundError, match="salsa.checkpoint"):
        DescriptorExtractor(SalsaConfig(checkpoint=str(tmp_path / "absent.pt")))


def test_training_states_are_read_too(tmp_path):
    model = build_model(SMALL, seed=1).eval()
    path = tmp_path / "final.pt"
    torch.save(
        {"format": "salsa-train-state", "version": 1, "model_state": model.state_dict(), "model_config": SMALL.to_dict(), "metadata": {"trained_on": "toy run", "subsets": 4}},
        path,
    )
    loaded = load_checkpoint(path)
    assert loaded.metadata.trained_on == "toy run" and loaded.metadata.extra == {"subsets": 4}
    torch.testing.assert_close(loaded.model.pca.weight, model.pca.weight)


def test_extractor_uses_the_configured_checkpoint(tmp_path):
    model = build_model(SMALL, seed=2).eval()
    path = save_checkpoint(tmp_path / "model.pt", model, CheckpointMetadata(trained_on="toy"))
    extractor = DescriptorExtractor(path)
    assert extractor.metadata.trained_on == "toy"
    descriptor = extractor.compute(_scan(1))
    assert descriptor.global_descriptor.shape == (16,) and descriptor.local_features.shape[1] == 16
    with torch.inference_mode():
        expected = model(VoxelBatch.from_clouds([voxelize(_scan(1))])).global_descriptor[0].numpy()
    np.testing.assert_allclose(descriptor.global_descriptor, expected, rtol=1e-6, atol=1e-7)


def test_a_scan_emptied_by_the_checkpoints_crop_says_so_and_how_to_change_it(tmp_path):
    """The message named only the ground height and sent the user to salsa.ground_height_m, which
    the checkpoint's recorded preprocessing overrides; here the crop radius emptied the scan."""
    model = build_model(SMALL, seed=2).eval()
    recorded = {"voxel_size_m": 0.5, "ground_height_m": -1.5, "crop_radius_m": 20.0, "max_voxels": None}
    path = save_checkpoint(tmp_path / "model.pt", model, CheckpointMetadata(trained_on="toy", preprocess=recorded))
    far = np.array([[30.0, 0.0, 0.5], [0.0, -25.0, 1.0]], dtype=np.float32)
    with pytest.raises(EmptyCloudError) as error:
        DescriptorExtractor(path).compute(far)
    message = str(error.value)
    assert "20 m" in message and "-1.5 m" in message
    assert "salsa.preprocess_from_checkpoint" in message
    with pytest.raises(EmptyCloudError) as error:
        DescriptorExtractor(SalsaConfig(checkpoint=str(path), preprocess_from_checkpoint=False, crop_radius_m=10.0)).compute(far)
    message = str(error.value)
    assert "10 m" in message and "salsa.crop_radius_m" in message and "preprocess_from_checkpoint" not in message


@pytest.mark.parametrize("missing", ["state_dict", "model_config"])
def test_a_checkpoint_without_its_weights_or_config_is_refused_by_name(tmp_path, missing):
    """A salsa-model dict without its state_dict or model_config failed with a bare KeyError."""
    path = save_checkpoint(tmp_path / "model.pt", build_model(SMALL), CheckpointMetadata())
    payload = torch.load(path, weights_only=True)
    del payload[missing]
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match=missing):
        load_checkpoint(path)
