"""SALSA aggregator and PCA whitening: pooling formula, query blocking, mixer layout, whitening."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from salsa_core.descriptor.aggregator import AttentionPooling, SalsaAggregator
from salsa_core.descriptor.pca import PcaWhitening


def test_attention_pooling_is_a_softmax_over_each_cloud_and_query_blocks_are_exact():
    generator = torch.Generator().manual_seed(0)
    features = torch.randn((300, 16), generator=generator, dtype=torch.float64)
    sizes = [120, 180]
    pooling = AttentionPooling(512, 16).double()
    tokens = pooling(features, sizes)
    assert tokens.shape == (2, 512, 16)
    for cloud, (start, size) in enumerate(zip([0, 120], sizes)):
        x = features[start : start + size]
        expected = torch.softmax(pooling.queries @ x.t() / 4.0, dim=1) @ x  # softmax over this cloud's points only
        torch.testing.assert_close(tokens[cloud], expected, rtol=1e-12, atol=1e-12)
    pooling.max_scores = 1000  # blocks of 5-8 queries
    torch.testing.assert_close(pooling(features, sizes), tokens, rtol=1e-12, atol=1e-12)


def test_pooling_logit_scale_multiplies_the_logits_and_concentrates_the_weights():
    generator = torch.Generator().manual_seed(1)
    features = torch.randn((400, 16), generator=generator, dtype=torch.float64)
    plain = AttentionPooling(64, 16).double()
    sharp = AttentionPooling(64, 16, logit_scale=8.0).double()
    sharp.load_state_dict(plain.state_dict())
    expected = torch.softmax(8.0 * plain.queries @ features.t() / 4.0, dim=1) @ features
    torch.testing.assert_close(sharp(features, [400])[0], expected, rtol=1e-12, atol=1e-12)

    def effective_points(pooling):
        weights = pooling.weights(features)
        return torch.exp(-(weights * weights.log()).sum(dim=1)).median()

    assert effective_points(sharp) < 0.5 * effective_points(plain)


def test_aggregator_mixes_tokens_then_channels_and_normalises():
    torch.manual_seed(0)
    aggregator = SalsaAggregator(dim=16, num_tokens=512, fuser_depth=4, out_tokens=128, out_channels=4).double()
    features = torch.randn((250, 16), dtype=torch.float64)
    out = aggregator(features, [250])
    assert out.shape == (1, 512) and aggregator.output_dim == 512
    torch.testing.assert_close(out.norm(dim=1), torch.ones(1, dtype=torch.float64))
    tokens = aggregator.fusers(aggregator.pooling(features, [250]))[0]  # (512, 16)
    mixed = aggregator.token_proj.weight @ tokens + aggregator.token_proj.bias[:, None]  # across tokens: (128, 16)
    mixed = mixed @ aggregator.channel_proj.weight.t() + aggregator.channel_proj.bias  # across channels: (128, 4)
    torch.testing.assert_close(out[0], F.normalize(mixed.flatten(), dim=0), rtol=1e-10, atol=1e-12)
    assert len(aggregator.fusers) == 4


def test_pca_whitening_decorrelates_and_normalises():
    rng = np.random.default_rng(0)
    basis = np.linalg.qr(rng.normal(size=(64, 64)))[0]
    descriptors = (rng.normal(size=(3000, 64)) * np.linspace(5.0, 0.1, 64)) @ basis.T + 3.0
    pca = PcaWhitening(64, 16).fit(descriptors)
    projected = F.linear(torch.from_numpy(descriptors).float(), pca.weight, pca.bias).double().numpy()
    np.testing.assert_allclose(projected.mean(axis=0), 0.0, atol=1e-3)
    np.testing.assert_allclose(np.cov(projected.T), np.eye(16), atol=1e-3)
    out = pca(torch.from_numpy(descriptors[:5]).float())
    assert out.shape == (5, 16)
    torch.testing.assert_close(out.norm(dim=1), torch.ones(5))
    assert not pca.weight.requires_grad
    with pytest.raises(ValueError, match="more than 16 descriptors"):
        PcaWhitening(64, 16).fit(descriptors[:16])
