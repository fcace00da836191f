"""The SALSA aggregator: local descriptors of one cloud -> one L2-normalised global descriptor.

Adaptive attention pooling (learned queries attend over the cloud's voxels, softmax over that
cloud only), a token fuser (residual MLPs per token), then a mixer (a linear map across tokens
and one across channels), flattened and L2-normalised.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


class AttentionPooling(nn.Module):
    """``softmax(s Q X^T / sqrt(D)) X`` per cloud, with learned queries Q (T, D) and no projections.

    ``s`` (``logit_scale``, 1 upstream) sharpens the softmax: with s = 1 and trained weights each
    query spreads its weight over ~94% of a 2500-voxel cloud (shipped weights; bench/bench_descriptor.py),
    so every token is close to the cloud's mean feature.

    The (T, N) attention matrix is built explicitly (twice as fast as ``scaled_dot_product_attention``
    on the CPU for these shapes), for at most ``max_scores`` entries at a time: larger clouds are
    pooled a block of queries at a time, which is exact since each query's softmax is over keys.
    """

    def __init__(self, num_tokens: int, dim: int, logit_scale: float = 1.0, max_scores: int = 1 << 24) -> None:
        super().__init__()
        self.queries = nn.Parameter(torch.randn(num_tokens, dim))
        self.scale = logit_scale * dim**-0.5
        self.max_scores = max_scores

    def weights(self, cloud: torch.Tensor, queries: torch.Tensor | None = None) -> torch.Tensor:
        """(N, D) features of one cloud -> (T', N) attention weights of ``queries`` (all T by default), rows summing to 1."""
        queries = self.queries if queries is None else queries
        return torch.softmax(queries @ cloud.t() * self.scale, dim=1)

    def _pool(self, cloud: torch.Tensor) -> torch.Tensor:
        """(N, D) -> (T, D)."""
        block = max(1, self.max_scores // cloud.shape[0])
        return torch.cat([self.weights(cloud, queries) @ cloud for queries in torch.split(self.queries, block)])

    def forward(self, features: torch.Tensor, cloud_sizes: list[int]) -> torch.Tensor:
        """(N, D) local features of consecutive clouds of ``cloud_sizes`` voxels -> (B, T, D) tokens."""
        return torch.stack([self._pool(cloud) for cloud in torch.split(features, cloud_sizes)])


class TokenFuser(nn.Module):
    """``x + fc2(relu(fc1(layernorm(x))))`` on every token."""

    def __init__(self, dim: int, mlp_ratio: float = 1.0) -> None:
        super().__init__()
        hidden = int(dim * mlp_ratio)
        self.norm = nn.LayerNorm(dim)
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)
        for linear in (self.fc1, self.fc2):
            nn.init.trunc_normal_(linear.weight, std=0.02)
            nn.init.zeros_(linear.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.fc2(torch.relu(self.fc1(self.norm(x))))


class SalsaAggregator(nn.Module):
    """Local features -> (B, out_tokens * out_channels) L2-normalised global descriptors.

    Args:
        dim: local descriptor size D.
        num_tokens: pooling queries T.
        fuser_depth: stacked token fusers.
        fuser_mlp_ratio: hidden width of the fusers relative to D.
        out_tokens: tokens after the linear map across tokens.
        out_channels: channels per token after the linear map across channels.
        pooling_logit_scale: multiplies the attention-pooling logits (1 = upstream).
    """

    def __init__(
        self,
        dim: int = 16,
        num_tokens: int = 512,
        fuser_depth: int = 4,
        fuser_mlp_ratio: float = 1.0,
        out_tokens: int = 128,
        out_channels: int = 4,
        pooling_logit_scale: float = 1.0,
    ) -> None:
        super().__init__()
        self.pooling = AttentionPooling(num_tokens, dim, pooling_logit_scale)
        self.fusers = nn.Sequential(*(TokenFuser(dim, fuser_mlp_ratio) for _ in range(fuser_depth)))
        self.token_proj = nn.Linear(num_tokens, out_tokens)
        self.channel_proj = nn.Linear(dim, out_channels)

    @property
    def output_dim(self) -> int:
        return self.token_proj.out_features * self.channel_proj.out_features

    def forward(self, features: torch.Tensor, cloud_sizes: list[int]) -> torch.Tensor:
        """(N, D) features of consecutive clouds -> (B, output_dim) unit-norm descriptors."""
        tokens = self.fusers(self.pooling(features, cloud_sizes))  # (B, T, D)
        mixed = self.token_proj(tokens.transpose(1, 2)).transpose(1, 2)  # (B, out_tokens, D)
        return F.normalize(self.channel_proj(mixed).flatten(1), dim=1)
