"""The SphereFormer transformer block: cubic and radial window attention, half the heads each."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from salsa_core.descriptor.window_attention import (
    WindowPartition,
    cartesian_to_spherical,
    partition_windows,
    window_attention,
)


@dataclass(frozen=True)
class LevelWindows:
    """Attention windows of the voxels of one level.

    Attributes:
        cubic: windows on x, y, z (m).
        radial: windows on azimuth (deg), polar angle (deg) and range (m).
    """

    cubic: WindowPartition
    radial: WindowPartition


def build_level_windows(
    xyz: torch.Tensor,
    batch: torch.Tensor,
    num_clouds: int,
    sort_key: torch.Tensor,
    cubic_window_m: float,
    radial_window: Sequence[float],
    grid_length: int,
    max_points: int,
    range_split_unit_m: float,
) -> LevelWindows:
    """Cubic and radial windows of one level's voxels.

    Args:
        xyz: (N, 3) float voxel positions in metres, sensor frame.
        batch: (N,) int64 cloud index.
        num_clouds: number of clouds.
        sort_key: (N,) int64 unique voxel key (orders points inside a window).
        cubic_window_m: edge of the cubic windows (m).
        radial_window: (azimuth deg, polar deg, range m) extent of the radial windows.
        grid_length: quantisation cells per window axis for the position encoding.
        max_points: largest attention chunk.
        range_split_unit_m: first bin width of the exponential range split (m).
    """
    cubic = partition_windows(xyz, batch, num_clouds, sort_key, [cubic_window_m] * 3, grid_length, max_points)
    radial = partition_windows(
        cartesian_to_spherical(xyz), batch, num_clouds, sort_key, radial_window, grid_length, max_points, range_split_unit_m
    )
    return LevelWindows(cubic=cubic, radial=radial)


class RelativePositionTables(nn.Module):
    """Learned query, key and value tables (L, 3, heads, head_dim) of the contextual encoding."""

    def __init__(self, length: int, num_heads: int, head_dim: int) -> None:
        super().__init__()
        self.query = nn.Parameter(torch.empty(length, 3, num_heads, head_dim))
        self.key = nn.Parameter(torch.empty(length, 3, num_heads, head_dim))
        self.value = nn.Parameter(torch.empty(length, 3, num_heads, head_dim))
        for table in (self.query, self.key, self.value):
            nn.init.trunc_normal_(table, std=0.02)


class SphericalWindowAttention(nn.Module):
    """Multi-head self-attention: the first half of the heads on cubic windows, the rest on radial.

    One shared qkv projection; the head outputs are concatenated and projected once.
    """

    def __init__(self, dim: int, head_dim: int, grid_length: int) -> None:
        super().__init__()
        if dim % head_dim:
            raise ValueError(f"channels {dim} must be a multiple of head_dim {head_dim}")
        self.num_heads = dim // head_dim
        if self.num_heads < 2:
            raise ValueError(f"{dim} channels of head_dim {head_dim} give {self.num_heads} head; at least 2 heads are needed (half cubic, half radial)")
        self.head_dim = head_dim
        self.cubic_heads = self.num_heads // 2
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.cubic_tables = RelativePositionTables(2 * grid_length - 1, self.cubic_heads, head_dim)
        self.radial_tables = RelativePositionTables(2 * grid_length, self.num_heads - self.cubic_heads, head_dim)

    def forward(self, x: torch.Tensor, windows: LevelWindows) -> torch.Tensor:
        """(N, C) -> (N, C)."""
        n, c = x.shape
        qkv = self.qkv(x).view(n, 3, self.num_heads, self.head_dim)
        query = qkv[:, 0] * self.head_dim**-0.5
        key, value = qkv[:, 1], qkv[:, 2]
        split = self.cubic_heads
        cubic = window_attention(
            query[:, :split], key[:, :split], value[:, :split], windows.cubic,
            self.cubic_tables.query, self.cubic_tables.key, self.cubic_tables.value,
        )
        radial = window_attention(
            query[:, split:], key[:, split:], value[:, split:], windows.radial,
            self.radial_tables.query, self.radial_tables.key, self.radial_tables.value,
        )
        return self.proj(torch.cat([cubic, radial], dim=1).reshape(n, c))


class DropPath(nn.Module):
    """Stochastic depth per voxel row: in training, zero a row with probability p and rescale the rest."""

    def __init__(self, p: float) -> None:
        super().__init__()
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = 1.0 - self.p
        return x * (torch.rand((x.shape[0], 1), device=x.device, dtype=x.dtype) < keep).to(x.dtype) / keep


class SphereFormerBlock(nn.Module):
    """Pre-LayerNorm transformer block: x + attn(norm(x)), then x + mlp(norm(x)) (GELU, ratio 4)."""

    def __init__(self, dim: int, head_dim: int, grid_length: int, mlp_ratio: float, drop_path: float) -> None:
        super().__init__()
        hidden = int(dim * mlp_ratio)
        self.norm1 = nn.LayerNorm(dim)
        self.attn = SphericalWindowAttention(dim, head_dim, grid_length)
        self.norm2 = nn.LayerNorm(dim)
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)
        self.drop_path = DropPath(drop_path)

    def forward(self, x: torch.Tensor, windows: LevelWindows) -> torch.Tensor:
        """(N, C) voxel features -> (N, C)."""
        x = x + self.drop_path(self.attn(self.norm1(x), windows))
        return x + self.drop_path(self.fc2(nn.functional.gelu(self.fc1(self.norm2(x)))))
