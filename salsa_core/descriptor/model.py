"""The SALSA network: SphereFormer U-Net backbone, attention-pooling aggregator, PCA whitening."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import torch
from torch import nn

from salsa_core.descriptor.aggregator import SalsaAggregator
from salsa_core.descriptor.backbone import SphereFormerUNet
from salsa_core.descriptor.pca import PcaWhitening
from salsa_core.descriptor.preprocess import VoxelizedCloud
from salsa_core.descriptor.sparse_tensor import SparseLevel


@dataclass(frozen=True)
class SalsaModelConfig:
    """Every hyperparameter of the network (defaults: the released SALSA model).

    Attributes:
        voxel_size_m: input voxel edge (m); the preprocessing must use the same.
        in_channels: input features per voxel (x, y, z in metres).
        channels: U-Net channels per level, finest first.
        block_reps: residual blocks per level and side of the U-Net.
        head_dim: channels per attention head.
        cubic_window_voxels: cubic window edge in voxels of each level.
        radial_window: (azimuth deg, polar deg, range m) radial window at the first level.
        cubic_window_scale: cubic window growth per level.
        radial_window_scale: angular radial window growth per level.
        grid_length: relative position cells per window axis.
        range_split_unit_m: first bin (m) of the exponential range split.
        mlp_ratio: transformer MLP width / channels.
        drop_path_rate: largest stochastic depth rate of the schedule.
        max_window_points: largest attention chunk (points); larger windows are split.
        bn_eps: BatchNorm epsilon.
        bn_momentum: BatchNorm momentum.
        local_dim: local descriptor size.
        num_tokens: attention-pooling queries.
        fuser_depth: token fusers.
        fuser_mlp_ratio: token fuser MLP width / local_dim.
        mixer_tokens: tokens after the across-token map.
        mixer_channels: channels per token after the across-channel map.
        pooling_logit_scale: multiplier of the attention-pooling logits Q X^T / sqrt(D) (1 = upstream).
        pca_dim: global descriptor size after PCA whitening.
    """

    voxel_size_m: float = 0.5
    in_channels: int = 3
    channels: tuple[int, ...] = (32, 64, 128)
    block_reps: int = 2
    head_dim: int = 16
    cubic_window_voxels: float = 6.0
    radial_window: tuple[float, float, float] = (2.0, 2.0, 80.0)
    cubic_window_scale: float = 2.0
    radial_window_scale: float = 1.5
    grid_length: int = 24
    range_split_unit_m: float = 0.0125
    mlp_ratio: float = 4.0
    drop_path_rate: float = 0.3
    max_window_points: int = 256
    bn_eps: float = 1e-4
    bn_momentum: float = 0.1
    local_dim: int = 16
    num_tokens: int = 512
    fuser_depth: int = 4
    fuser_mlp_ratio: float = 1.0
    mixer_tokens: int = 128
    mixer_channels: int = 4
    pooling_logit_scale: float = 1.0
    pca_dim: int = 256

    def to_dict(self) -> dict[str, Any]:
        """Plain types only (lists for tuples), safe for ``torch.load(weights_only=True)``."""
        return {key: list(value) if isinstance(value, tuple) else value for key, value in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SalsaModelConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ValueError naming them."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown SALSA model config keys {unknown}; known keys are {sorted(known)}")
        return cls(**{key: tuple(value) if isinstance(value, list) else value for key, value in data.items()})


@dataclass(frozen=True)
class VoxelBatch:
    """Voxelized clouds concatenated for the network, cloud after cloud.

    Attributes:
        points: (N, 3) float32 voxel positions (m, sensor frame), also the input features.
        coords: (N, 3) int64 voxel grid coordinates, each cloud shifted to start at 0.
        batch: (N,) int64 cloud index of each voxel, non-decreasing.
        cloud_sizes: voxels per cloud (each >= 1).
    """

    points: torch.Tensor
    coords: torch.Tensor
    batch: torch.Tensor
    cloud_sizes: tuple[int, ...]

    @classmethod
    def from_clouds(cls, clouds: Sequence[VoxelizedCloud], device: torch.device | str = "cpu") -> VoxelBatch:
        """Concatenate voxelized clouds; every cloud must have at least one voxel."""
        if not clouds:
            raise ValueError("a batch needs at least one cloud")
        sizes = tuple(len(cloud) for cloud in clouds)
        empty = [index for index, size in enumerate(sizes) if size == 0]
        if empty:
            raise ValueError(f"clouds {empty} of the batch have no voxel; drop them before batching")
        batch = torch.repeat_interleave(torch.arange(len(clouds)), torch.tensor(sizes))
        return cls(
            points=torch.cat([cloud.points for cloud in clouds]).to(device),
            coords=torch.cat([cloud.coords for cloud in clouds]).to(device),
            batch=batch.to(device),
            cloud_sizes=sizes,
        )

    @property
    def num_clouds(self) -> int:
        return len(self.cloud_sizes)


@dataclass(frozen=True)
class SalsaOutput:
    """What the network gives for a batch.

    Attributes:
        local_features: (N, local_dim) float32 per voxel, in the order of the batch's voxels.
        raw_global: (B, mixer_tokens * mixer_channels) unit-norm descriptors before PCA.
        global_descriptor: (B, pca_dim) unit-norm descriptors after PCA whitening.
        cloud_sizes: voxels per cloud, to split ``local_features``.
    """

    local_features: torch.Tensor
    raw_global: torch.Tensor
    global_descriptor: torch.Tensor
    cloud_sizes: tuple[int, ...]

    def local_features_per_cloud(self) -> tuple[torch.Tensor, ...]:
        return torch.split(self.local_features, list(self.cloud_sizes))


class SalsaModel(nn.Module):
    """Voxels of a batch of clouds -> local descriptors per voxel and one global descriptor per cloud."""

    def __init__(self, config: SalsaModelConfig = SalsaModelConfig()) -> None:
        super().__init__()
        self.config = config
        self.backbone = SphereFormerUNet(
            in_channels=config.in_channels,
            channels=config.channels,
            block_reps=config.block_reps,
            head_dim=config.head_dim,
            voxel_size_m=config.voxel_size_m,
            cubic_window_voxels=config.cubic_window_voxels,
            radial_window=config.radial_window,
            cubic_window_scale=config.cubic_window_scale,
            radial_window_scale=config.radial_window_scale,
            grid_length=config.grid_length,
            range_split_unit_m=config.range_split_unit_m,
            mlp_ratio=config.mlp_ratio,
            drop_path_rate=config.drop_path_rate,
            out_channels=config.local_dim,
            max_window_points=config.max_window_points,
            bn_eps=config.bn_eps,
            bn_momentum=config.bn_momentum,
        )
        self.aggregator = SalsaAggregator(
            dim=config.local_dim,
            num_tokens=config.num_tokens,
            fuser_depth=config.fuser_depth,
            fuser_mlp_ratio=config.fuser_mlp_ratio,
            out_tokens=config.mixer_tokens,
            out_channels=config.mixer_channels,
            pooling_logit_scale=config.pooling_logit_scale,
        )
        self.pca = PcaWhitening(self.aggregator.output_dim, config.pca_dim)

    def local_features(self, batch: VoxelBatch) -> torch.Tensor:
        """(N, local_dim) float local descriptors of the batch's voxels, in the batch's order."""
        return self.backbone(batch.points, SparseLevel(batch.coords, batch.batch, batch.points, batch.num_clouds))

    def forward(self, batch: VoxelBatch) -> SalsaOutput:
        local = self.local_features(batch)
        raw = self.aggregator(local, list(batch.cloud_sizes))
        return SalsaOutput(local_features=local, raw_global=raw, global_descriptor=self.pca(raw), cloud_sizes=batch.cloud_sizes)


def build_model(config: SalsaModelConfig = SalsaModelConfig(), seed: int = 0) -> SalsaModel:
    """A model with weights drawn from ``seed`` (the global torch RNG is left untouched)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return SalsaModel(config)


@dataclass(frozen=True)
class ParameterCount:
    """Number of parameters (weights, not buffers) per part of the model."""

    backbone: int
    aggregator: int
    pca: int

    @property
    def total(self) -> int:
        return self.backbone + self.aggregator + self.pca


def count_parameters(model: SalsaModel) -> ParameterCount:
    """Parameters of the backbone, the aggregator and the PCA (fitted ones included)."""

    def count(module: nn.Module) -> int:
        return sum(parameter.numel() for parameter in module.parameters())

    return ParameterCount(backbone=count(model.backbone), aggregator=count(model.aggregator), pca=count(model.pca))
