"""SALSA input preprocessing: zero and ground removal, then one point per voxel.

The result does not depend on the order of the input points: each voxel keeps the point
closest to the voxel centre (exact ties broken by the smallest x, then y, then z), and the
voxels come out sorted by their grid coordinates.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch

logger = logging.getLogger(__name__)

_AXIS_BITS = 21  # grid coordinates packed into one int64 key, 21 bits per axis


class EmptyCloudError(ValueError):
    """No point is left for the descriptor after zero, non-finite and ground removal."""


@dataclass(frozen=True)
class VoxelizedCloud:
    """One scan reduced to one point per voxel, ready for the SALSA network.

    Attributes:
        points: (M, 3) float32 x, y, z in metres, sensor frame: the kept raw point of each voxel.
            It is both the voxel position and the 3-channel input feature.
        coords: (M, 3) int64 voxel grid coordinates ``round(points / voxel_size_m)`` shifted so
            that each axis starts at 0 for this cloud.
        voxel_size_m: edge of the voxel grid in metres.
    """

    points: torch.Tensor
    coords: torch.Tensor
    voxel_size_m: float

    def __len__(self) -> int:
        return int(self.points.shape[0])


def _as_xyz(points: np.ndarray | torch.Tensor) -> torch.Tensor:
    """(N, 3) float32 CPU tensor of the first three columns of ``points``."""
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be an (N, 3) array of x, y, z in metres, got shape {tuple(points.shape)}")
    if isinstance(points, np.ndarray):
        points = torch.from_numpy(np.ascontiguousarray(points[:, :3]))
    return points[:, :3].to(device="cpu", dtype=torch.float32)


def _one_per_voxel(points: torch.Tensor, voxel: torch.Tensor, num_voxels: int) -> torch.Tensor:
    """Index of one point per voxel that does not depend on the order of the points.

    The kept point minimises, in this order, the score, then x, then y, then z; points equal
    in all four are identical, so which of them is kept makes no difference.

    Args:
        points: (N, 4) float64: squared distance to the voxel centre (m^2), then x, y, z (m).
        voxel: (N,) int64 voxel index of each point, in [0, num_voxels).
        num_voxels: number of voxels.

    Returns:
        (num_voxels,) int64 index into ``points`` of the kept point of each voxel.
    """
    alive = torch.arange(points.shape[0])
    for column in range(points.shape[1]):
        value = points[alive, column]
        best = torch.full((num_voxels,), float("inf"), dtype=value.dtype)
        best.scatter_reduce_(0, voxel[alive], value, reduce="amin")
        alive = alive[value == best[voxel[alive]]]
        if alive.numel() == num_voxels:
            break
    kept = torch.empty(num_voxels, dtype=torch.int64)
    kept[voxel[alive]] = alive
    return kept


def voxelize(
    points: np.ndarray | torch.Tensor,
    voxel_size_m: float = 0.5,
    ground_height_m: float | None = -1.5,
    max_voxels: int | None = None,
    seed: int = 0,
    crop_radius_m: float | None = None,
) -> VoxelizedCloud:
    """Remove zero, non-finite, ground and far points, then keep one point per voxel.

    Args:
        points: (N, 3) or (N, >3) float x, y, z (extra columns such as intensity are ignored),
            metres, sensor frame.
        voxel_size_m: voxel edge in metres; voxel grid coordinates are ``round(xyz / size)``.
        ground_height_m: points with z below this height (metres, sensor frame) are removed;
            None keeps every height.
        max_voxels: when more voxels than this remain, a uniform random subset of this size is
            kept (seeded by ``seed``, so the choice is reproducible); None keeps all.
        seed: seed of the voxel subsampling.
        crop_radius_m: points farther than this from the sensor (metres) are removed; None
            keeps every range.

    Returns:
        The voxelized cloud; it has 0 voxels when no point survives the filters.

    Raises:
        ValueError: ``points`` is not a 2-D array with at least 3 columns, or the cloud spans
            more voxels per axis than the grid key can hold.
    """
    xyz = _as_xyz(points)
    keep = torch.isfinite(xyz).all(dim=1) & (xyz != 0).any(dim=1)
    if ground_height_m is not None:
        keep &= xyz[:, 2] >= ground_height_m
    if crop_radius_m is not None:
        keep &= xyz.norm(dim=1) <= crop_radius_m
    xyz = xyz[keep]
    if xyz.shape[0] == 0:
        empty = torch.zeros((0, 3))
        return VoxelizedCloud(points=empty, coords=empty.long(), voxel_size_m=voxel_size_m)

    grid = torch.round(xyz / voxel_size_m).long()
    grid_min = grid.min(dim=0).values
    shifted = grid - grid_min
    extent = int(shifted.max())
    if extent >= 1 << _AXIS_BITS:
        raise ValueError(
            f"the cloud spans {extent} voxels of {voxel_size_m} m along one axis (limit {1 << _AXIS_BITS}); "
            "remove far outliers or use a larger voxel size"
        )
    key = (shifted[:, 0] << (2 * _AXIS_BITS)) | (shifted[:, 1] << _AXIS_BITS) | shifted[:, 2]
    unique_key, voxel = torch.unique(key, sorted=True, return_inverse=True)
    centre_offset = xyz.double() - grid.double() * voxel_size_m
    scores = torch.cat([(centre_offset**2).sum(dim=1, keepdim=True), xyz.double()], dim=1)
    kept = _one_per_voxel(scores, voxel, unique_key.numel())

    if max_voxels is not None and kept.numel() > max_voxels:
        generator = torch.Generator().manual_seed(seed)
        subset = torch.randperm(kept.numel(), generator=generator)[:max_voxels].sort().values
        logger.debug("voxelize: %d voxels subsampled to %d", kept.numel(), max_voxels)
        kept = kept[subset]

    coords = grid[kept]
    return VoxelizedCloud(points=xyz[kept], coords=coords - coords.min(dim=0).values, voxel_size_m=voxel_size_m)
