"""Import of the released SALSA files, tested on state dicts with the release's key names and shapes."""

import numpy as np
import pytest
import torch

from salsa_core.descriptor.checkpoint import CheckpointError, load_checkpoint, load_weights
from salsa_core.descriptor.convert_upstream import convert_upstream_checkpoint, convert_upstream_state_dict
from salsa_core.descriptor.extractor import DescriptorExtractor
from salsa_core.descriptor.model import SalsaModel, count_parameters
from salsa_core.descriptor.sparse_tensor import SparseLevel


def release_state(seed: int = 0) -> tuple[dict, dict]:
    """Random tensors under the names and shapes of raktimgg/SALSA's model_26.pth and pca_model.pth.

    Written from the upstream module tree (Semantic U-Net with spconv layers, SphereFormer blocks,
    AdaptivePooling, Mixer; PCAModel with a 1x1 Conv2d), independently of the converter's table.
    """
    generator = torch.Generator().manual_seed(seed)
    state: dict[str, torch.Tensor] = {}

    def rand(*shape):
        return torch.randn(shape, generator=generator)

    def batch_norm(prefix, c):
        state.update({f"{prefix}.weight": rand(c), f"{prefix}.bias": rand(c), f"{prefix}.running_mean": rand(c)})
        state.update({f"{prefix}.running_var": rand(c).abs() + 0.5, f"{prefix}.num_batches_tracked": torch.tensor(7)})

    def linear(prefix, out, inp):
        state.update({f"{prefix}.weight": rand(out, inp), f"{prefix}.bias": rand(out)})

    def spconv(name, out, kernel, inp):
        state[name] = rand(out, kernel, kernel, kernel, inp)

    planes = [32, 64, 128]
    spconv("feature_extractor.input_conv.0.weight", 32, 3, 3)
    for level, c in enumerate(planes):
        unet = "feature_extractor.unet." + "u." * level
        for block in range(2):
            branch = f"{unet}blocks.block{block}.conv_branch"
            batch_norm(f"{branch}.0", c)
            spconv(f"{branch}.2.weight", c, 3, c)
            batch_norm(f"{branch}.3", c)
            spconv(f"{branch}.5.weight", c, 3, c)
        block = f"{unet}transformer_block"
        heads = c // 16
        for norm in ("norm1", "norm2"):
            state.update({f"{block}.{norm}.weight": rand(c), f"{block}.{norm}.bias": rand(c)})
        for role in ("query", "key", "value"):
            state[f"{block}.attn.relative_pos_{role}_table"] = rand(47, 3, heads // 2, 16)
            state[f"{block}.attn.relative_pos_{role}_table_sphere"] = rand(48, 3, heads - heads // 2, 16)
        linear(f"{block}.attn.qkv", 3 * c, c)
        linear(f"{block}.attn.proj", c, c)
        linear(f"{block}.mlp.fc1", 4 * c, c)
        linear(f"{block}.mlp.fc2", c, 4 * c)
        if level == len(planes) - 1:
            continue
        batch_norm(f"{unet}conv.0", c)
        spconv(f"{unet}conv.2.weight", planes[level + 1], 2, c)
        batch_norm(f"{unet}deconv.0", planes[level + 1])
        spconv(f"{unet}deconv.2.weight", c, 2, planes[level + 1])
        for block_index in range(2):
            tail = f"{unet}blocks_tail.block{block_index}"
            c_in = c * (2 - block_index)
            if c_in != c:
                spconv(f"{tail}.i_branch.0.weight", c, 1, c_in)
            batch_norm(f"{tail}.conv_branch.0", c_in)
            spconv(f"{tail}.conv_branch.2.weight", c, 3, c_in)
            batch_norm(f"{tail}.conv_branch.3", c)
            spconv(f"{tail}.conv_branch.5.weight", c, 3, c)
    batch_norm("feature_extractor.output_layer.0", 32)
    linear("feature_extractor.linear", 16, 32)
    state["attpool.query"] = rand(512, 16)
    for index in range(4):
        state.update({f"descriptor_extractor.mix.{index}.mix.0.weight": rand(16), f"descriptor_extractor.mix.{index}.mix.0.bias": rand(16)})
        linear(f"descriptor_extractor.mix.{index}.mix.1", 16, 16)
        linear(f"descriptor_extractor.mix.{index}.mix.3", 16, 16)
    linear("descriptor_extractor.row_proj", 4, 16)
    linear("descriptor_extractor.channel_proj", 128, 512)
    pca_weight, pca_bias = rand(256, 512, 1, 1), rand(256)
    pca = {"pca_conv.weight": pca_weight, "pca_conv.bias": pca_bias, "layer.0.weight": pca_weight, "layer.0.bias": pca_bias}
    return state, pca


@pytest.fixture(scope="module")
def release():
    return release_state()


def test_every_release_tensor_lands_in_the_model(release):
    state, pca = release
    converted = convert_upstream_state_dict(state, pca)
    model = SalsaModel()
    assert set(converted) == set(model.state_dict())
    model.load_state_dict(converted, strict=True)
    released_parameters = sum(t.numel() for k, t in state.items() if not k.endswith(("running_mean", "running_var", "num_batches_tracked")))
    assert count_parameters(model).backbone + count_parameters(model).aggregator == released_parameters


def test_layouts_are_mapped(release):
    state, pca = release
    converted = convert_upstream_state_dict(state, pca)
    theirs = state["feature_extractor.unet.u.conv.2.weight"]  # (128, 2, 2, 2, 64): C_out, kx, ky, kz, C_in
    ours = converted["backbone.downs.1.conv.weight"]  # (8, 64, 128)
    for kx, ky, kz, c_in, c_out in [(0, 0, 0, 0, 0), (1, 0, 1, 5, 17), (1, 1, 1, 63, 127), (0, 1, 0, 9, 2)]:
        assert ours[(kx * 2 + ky) * 2 + kz, c_in, c_out] == theirs[c_out, kx, ky, kz, c_in]
    assert torch.equal(converted["aggregator.token_proj.weight"], state["descriptor_extractor.channel_proj.weight"])
    assert torch.equal(converted["aggregator.channel_proj.weight"], state["descriptor_extractor.row_proj.weight"])
    assert torch.equal(converted["pca.weight"], pca["pca_conv.weight"][:, :, 0, 0])
    assert torch.equal(
        converted["backbone.decoders.0.0.shortcut.weight"][0], state["feature_extractor.unet.blocks_tail.block0.i_branch.0.weight"][:, 0, 0, 0, :].t()
    )
    assert torch.equal(converted["backbone.transformers.2.attn.radial_tables.value"], state["feature_extractor.unet.u.u.transformer_block.attn.relative_pos_value_table_sphere"])


def test_converted_stem_applies_the_spconv_kernel_as_a_correlation(release):
    """Output voxel p sums W[:, kx, ky, kz, :] @ x[p + (kx, ky, kz) - 1] (spconv's submanifold convention)."""
    state, pca = release
    model = SalsaModel()
    model.load_state_dict(convert_upstream_state_dict(state, pca))
    coords = torch.tensor([[1, 1, 1], [2, 1, 1], [1, 0, 2], [3, 3, 3]])
    features = torch.randn(4, 3, dtype=torch.float64)
    level = SparseLevel(coords, torch.zeros(4, dtype=torch.int64), coords.float(), 1)
    result = model.backbone.stem.double()(features, level)
    upstream = state["feature_extractor.input_conv.0.weight"].double()
    expected = torch.zeros(4, 32, dtype=torch.float64)
    for p, cell in enumerate(coords.tolist()):
        for q, other in enumerate(coords.tolist()):
            offset = [o - c + 1 for o, c in zip(other, cell)]
            if all(0 <= k <= 2 for k in offset):
                expected[p] += upstream[:, offset[0], offset[1], offset[2], :] @ features[q]
    torch.testing.assert_close(result, expected)


def test_mismatched_release_files_name_the_keys(release):
    state, pca = release
    broken = dict(state)
    del broken["attpool.query"]
    broken["feature_extractor.unet.extra.weight"] = torch.zeros(1)
    with pytest.raises(CheckpointError) as error:
        convert_upstream_state_dict(broken, pca)
    assert "missing upstream keys (1): attpool.query" in str(error.value)
    assert "unknown upstream keys (1): feature_extractor.unet.extra.weight" in str(error.value)
    with pytest.raises(CheckpointError, match="pca_conv.weight"):
        convert_upstream_state_dict(state, {"weight": torch.zeros(256, 512)})
    misshapen = dict(state)
    misshapen["attpool.query"] = torch.zeros(256, 16)
    with pytest.raises(CheckpointError, match=r"aggregator.pooling.queries: file \(256, 16\) vs model \(512, 16\)"):
        load_weights(SalsaModel(), convert_upstream_state_dict(misshapen, pca), "model_26.pth")


def test_converted_files_load_in_the_extractor(release, tmp_path):
    state, pca = release
    torch.save({f"module.{k}": v for k, v in state.items()}, tmp_path / "model_26.pth")  # DataParallel prefix
    torch.save(pca, tmp_path / "pca_model.pth")
    out = convert_upstream_checkpoint(tmp_path / "model_26.pth", tmp_path / "pca_model.pth", tmp_path / "salsa.pt")
    loaded = load_checkpoint(out)
    assert loaded.metadata.pca_fitted and "model_26.pth" in loaded.metadata.source
    torch.testing.assert_close(loaded.model.pca.bias, pca["pca_conv.bias"])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        descriptor = DescriptorExtractor(out).compute(np.random.default_rng(0).uniform(-10, 10, (800, 3)).astype(np.float32))
    finally:
        torch.set_num_threads(threads)
    assert descriptor.global_descriptor.shape == (256,)
