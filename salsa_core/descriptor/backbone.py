"""The SALSA feature extractor: a sparse U-Net with a SphereFormer block per encoder level.

stem (submanifold 3 -> C0) -> per level l: residual blocks, SphereFormer block, then (except the
last level) BN-ReLU-conv k2 s2 down to level l + 1 ... and back up: BN-ReLU-inverse conv,
concatenate with the skip, residual blocks -> BN-ReLU-Linear: one local descriptor per voxel.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from salsa_core.descriptor.sparse_conv import SparseConv3d, SparseInverseConv3d, SubMConv3d
from salsa_core.descriptor.sparse_tensor import SparseLevel
from salsa_core.descriptor.sphereformer import SphereFormerBlock, build_level_windows


class SparseBatchNorm(nn.BatchNorm1d):
    """BatchNorm over the voxels of a batch (the rows of an (N, C) feature tensor), then ReLU."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.relu(super().forward(x))


class ResidualBlock(nn.Module):
    """BN-ReLU-SubMConv3 twice, plus the input (through a 1x1x1 SubMConv when channels change)."""

    def __init__(self, in_channels: int, out_channels: int, bn_eps: float, bn_momentum: float) -> None:
        super().__init__()
        self.shortcut = SubMConv3d(in_channels, out_channels, kernel_size=1) if in_channels != out_channels else None
        self.norm1 = SparseBatchNorm(in_channels, eps=bn_eps, momentum=bn_momentum)
        self.conv1 = SubMConv3d(in_channels, out_channels)
        self.norm2 = SparseBatchNorm(out_channels, eps=bn_eps, momentum=bn_momentum)
        self.conv2 = SubMConv3d(out_channels, out_channels)

    def forward(self, x: torch.Tensor, level: SparseLevel) -> torch.Tensor:
        """(N, C_in) -> (N, C_out) on the voxels of ``level``."""
        identity = x if self.shortcut is None else self.shortcut(x, level)
        y = self.conv1(self.norm1(x), level)
        return self.conv2(self.norm2(y), level) + identity


class Downsample(nn.Module):
    """BN-ReLU then the k2 s2 sparse convolution to the next level."""

    def __init__(self, in_channels: int, out_channels: int, bn_eps: float, bn_momentum: float) -> None:
        super().__init__()
        self.norm = SparseBatchNorm(in_channels, eps=bn_eps, momentum=bn_momentum)
        self.conv = SparseConv3d(in_channels, out_channels)

    def forward(self, x: torch.Tensor, level: SparseLevel) -> torch.Tensor:
        return self.conv(self.norm(x), level)


class Upsample(nn.Module):
    """BN-ReLU then the inverse convolution from ``level.downsampled`` back to ``level``."""

    def __init__(self, in_channels: int, out_channels: int, bn_eps: float, bn_momentum: float) -> None:
        super().__init__()
        self.norm = SparseBatchNorm(in_channels, eps=bn_eps, momentum=bn_momentum)
        self.conv = SparseInverseConv3d(in_channels, out_channels)

    def forward(self, x: torch.Tensor, level: SparseLevel) -> torch.Tensor:
        return self.conv(self.norm(x), level)


class SphereFormerUNet(nn.Module):
    """Sparse U-Net with SphereFormer attention; one local descriptor per input voxel.

    Args:
        in_channels: input feature channels (3: x, y, z in metres).
        channels: channels per level, finest first; level l has voxels of ``voxel_size_m * 2**l``.
        block_reps: residual blocks per level in the encoder and in the decoder.
        head_dim: channels per attention head (heads per level = channels / head_dim).
        voxel_size_m: input voxel edge (m).
        cubic_window_voxels: cubic window edge in voxels of the level (6: 3 / 6 / 12 m).
        radial_window: (azimuth deg, polar deg, range m) radial window at the first level.
        cubic_window_scale: cubic window growth per level.
        radial_window_scale: growth of the radial windows' two angles per level (range fixed).
        grid_length: position-encoding cells per window axis.
        range_split_unit_m: first bin width (m) of the exponential range split of radial windows.
        mlp_ratio: hidden width of the transformer MLP relative to the channels.
        drop_path_rate: stochastic depth; level l uses ``linspace(0, rate, 2 L + 1)[l]``.
        out_channels: local descriptor size.
        max_window_points: largest attention chunk; bigger windows are split.
        bn_eps, bn_momentum: BatchNorm settings.
    """

    def __init__(
        self,
        in_channels: int = 3,
        channels: Sequence[int] = (32, 64, 128),
        block_reps: int = 2,
        head_dim: int = 16,
        voxel_size_m: float = 0.5,
        cubic_window_voxels: float = 6.0,
        radial_window: Sequence[float] = (2.0, 2.0, 80.0),
        cubic_window_scale: float = 2.0,
        radial_window_scale: float = 1.5,
        grid_length: int = 24,
        range_split_unit_m: float = 0.0125,
        mlp_ratio: float = 4.0,
        drop_path_rate: float = 0.3,
        out_channels: int = 16,
        max_window_points: int = 256,
        bn_eps: float = 1e-4,
        bn_momentum: float = 0.1,
    ) -> None:
        super().__init__()
        num_levels = len(channels)
        self.num_levels = num_levels
        self.grid_length = grid_length
        self.range_split_unit_m = range_split_unit_m
        self.max_window_points = max_window_points
        self.cubic_windows_m = [voxel_size_m * cubic_window_voxels * cubic_window_scale**level for level in range(num_levels)]
        self.radial_windows = [
            (radial_window[0] * radial_window_scale**level, radial_window[1] * radial_window_scale**level, radial_window[2])
            for level in range(num_levels)
        ]
        drop_path = torch.linspace(0.0, drop_path_rate, 2 * num_levels + 1).tolist()
        bn = {"bn_eps": bn_eps, "bn_momentum": bn_momentum}

        self.stem = SubMConv3d(in_channels, channels[0])
        self.encoders = nn.ModuleList(
            nn.ModuleList(ResidualBlock(c, c, **bn) for _ in range(block_reps)) for c in channels
        )
        self.transformers = nn.ModuleList(
            SphereFormerBlock(c, head_dim, grid_length, mlp_ratio, drop_path[level]) for level, c in enumerate(channels)
        )
        self.downs = nn.ModuleList(Downsample(channels[l], channels[l + 1], **bn) for l in range(num_levels - 1))
        self.ups = nn.ModuleList(Upsample(channels[l + 1], channels[l], **bn) for l in range(num_levels - 1))
        self.decoders = nn.ModuleList(
            nn.ModuleList(ResidualBlock(channels[l] * (2 if i == 0 else 1), channels[l], **bn) for i in range(block_reps))
            for l in range(num_levels - 1)
        )
        self.head_norm = SparseBatchNorm(channels[0], eps=bn_eps, momentum=bn_momentum)
        self.head = nn.Linear(channels[0], out_channels)

    def forward(self, features: torch.Tensor, level: SparseLevel) -> torch.Tensor:
        """(N, in_channels) input features on the voxels of ``level`` -> (N, out_channels)."""
        levels = [level]
        for _ in range(self.num_levels - 1):
            levels.append(levels[-1].downsampled)
        x = self.stem(features, level)
        skips = []
        for index, current in enumerate(levels):
            for block in self.encoders[index]:
                x = block(x, current)
            windows = build_level_windows(
                current.xyz,
                current.batch,
                current.num_clouds,
                current.keys,
                self.cubic_windows_m[index],
                self.radial_windows[index],
                self.grid_length,
                self.max_window_points,
                self.range_split_unit_m,
            )
            x = self.transformers[index](x, windows)
            if index < self.num_levels - 1:
                skips.append(x)
                x = self.downs[index](x, current)
        for index in reversed(range(self.num_levels - 1)):
            x = torch.cat([skips[index], self.ups[index](x, levels[index])], dim=1)
            for block in self.decoders[index]:
                x = block(x, levels[index])
        return self.head(self.head_norm(x))
