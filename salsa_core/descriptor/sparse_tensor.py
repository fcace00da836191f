"""Active voxels of a batch of clouds at one U-Net level, and their cached neighbour maps.

Voxels are addressed by (cloud index, x, y, z) packed into one int64 key; neighbours are read
from a dense index grid over the batch's bounding box (or found by ``searchsorted`` on the sorted
keys when that grid would be too large). Each map is computed once per level and reused by every
convolution of that level (and by the backward pass; the strided map, transposed, also by the
inverse convolution).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cached_property

import torch

_AXIS_BITS = 18  # bits per grid axis in a voxel key (coordinates + 1 must stay below 2**18)
_BATCH_BITS = 63 - 3 * _AXIS_BITS  # bits left for the cloud index
DENSE_LOOKUP_MAX_CELLS = 1 << 24  # neighbours are looked up in a dense index grid up to this size, else by binary search
_NEIGHBOUR_OFFSETS = tuple(delta for delta in itertools.product((-1, 0, 1), repeat=3) if delta != (0, 0, 0))


@dataclass(frozen=True)
class KernelMap:
    """Input -> output voxel pairs of a strided sparse convolution, grouped by kernel offset.

    Pairs of kernel offset ``k`` are ``in_index[bounds[k]:bounds[k+1]]`` ->
    ``out_index[bounds[k]:bounds[k+1]]``: output voxel ``o`` receives ``W[k]`` applied to input
    voxel ``i``. Offset ``k`` enumerates the kernel cells x-major: ``k = (dx * s + dy) * s + dz``
    for a kernel of side ``s`` with ``dx, dy, dz`` in ``[0, s)``.

    Attributes:
        in_index: (P,) int64 input voxel of each pair.
        out_index: (P,) int64 output voxel of each pair.
        bounds: (K + 1,) python ints, start of each offset's pairs, then P.
        num_in: number of input voxels.
        num_out: number of output voxels.
        identity_offset: an offset whose pairs are ``i -> i`` for every voxel (the centre of a
            submanifold kernel, ``num_in == num_out``); applied as one dense product and not
            listed in the pairs (its bounds are empty). None for strided maps.
    """

    in_index: torch.Tensor
    out_index: torch.Tensor
    bounds: tuple[int, ...]
    num_in: int
    num_out: int
    identity_offset: int | None = None

    @property
    def kernel_volume(self) -> int:
        return len(self.bounds) - 1

    @cached_property
    def transposed(self) -> KernelMap:
        """The same pairs with inputs and outputs swapped (inverse convolution, backward pass)."""
        return KernelMap(self.out_index, self.in_index, self.bounds, self.num_out, self.num_in, self.identity_offset)


def _group_by_offset(offset: torch.Tensor, in_index: torch.Tensor, out_index: torch.Tensor, volume: int, num_in: int, num_out: int) -> KernelMap:
    """Sort pairs by their kernel offset (stable, so each group keeps its output order)."""
    order = torch.argsort(offset, stable=True)
    counts = torch.bincount(offset, minlength=volume)
    bounds = [0] + torch.cumsum(counts, 0).tolist()
    return KernelMap(in_index[order], out_index[order], tuple(bounds), num_in, num_out)


class SparseLevel:
    """The active voxels of one level, for a batch of clouds.

    Args:
        coords: (N, 3) int64 non-negative voxel grid coordinates of this level.
        batch: (N,) int64 cloud index of each voxel, in [0, num_clouds).
        xyz: (N, 3) float32 position of each voxel in metres, sensor frame (the kept point at the
            first level, the mean of the merged voxels' positions below).
        num_clouds: number of clouds in the batch.

    Voxels must be unique per cloud. Neighbour maps are built on first use and cached.
    """

    def __init__(self, coords: torch.Tensor, batch: torch.Tensor, xyz: torch.Tensor, num_clouds: int) -> None:
        if coords.shape[0] and int(coords.max()) + 2 >= 1 << _AXIS_BITS:
            raise ValueError(f"voxel coordinates reach {int(coords.max())}; at most {(1 << _AXIS_BITS) - 3} fit the key")
        if coords.shape[0] and int(coords.min()) < 0:
            raise ValueError("voxel coordinates must be non-negative; shift each cloud's coordinates to start at 0")
        if num_clouds >= 1 << _BATCH_BITS:
            raise ValueError(f"at most {(1 << _BATCH_BITS) - 1} clouds fit in one batch, got {num_clouds}")
        self.coords = coords
        self.batch = batch
        self.xyz = xyz
        self.num_clouds = num_clouds

    def __len__(self) -> int:
        return int(self.coords.shape[0])

    @staticmethod
    def _key(coords: torch.Tensor, batch: torch.Tensor) -> torch.Tensor:
        """(N,) int64 key of (batch, coords + 1); the +1 leaves room for offsets of -1."""
        shifted = coords + 1
        return (
            (batch << (3 * _AXIS_BITS))
            | (shifted[:, 0] << (2 * _AXIS_BITS))
            | (shifted[:, 1] << _AXIS_BITS)
            | shifted[:, 2]
        )

    @cached_property
    def keys(self) -> torch.Tensor:
        """(N,) int64 key of each voxel (unique, ordered like the voxels)."""
        return self._key(self.coords, self.batch)

    def _neighbours(self) -> torch.Tensor:
        """(26, N) int64 index of the voxel at each non-centre 3x3x3 offset of each voxel, -1 if none.

        A dense index grid over the batch's bounding box (cheap to fill and read) when it has at
        most ``DENSE_LOOKUP_MAX_CELLS`` cells; otherwise a binary search on the sorted keys.
        """
        n = len(self)
        device = self.coords.device
        if n == 0:
            return torch.empty((26, 0), dtype=torch.int64, device=device)
        deltas = torch.tensor(_NEIGHBOUR_OFFSETS, dtype=torch.int64, device=device)  # (26, 3)
        dims = (self.coords.max(dim=0).values + 3).tolist()  # one free cell on each side
        if self.num_clouds * dims[0] * dims[1] * dims[2] <= DENSE_LOOKUP_MAX_CELLS:
            strides = torch.tensor([dims[1] * dims[2], dims[2], 1], dtype=torch.int64, device=device)
            cloud_cells = dims[0] * dims[1] * dims[2]
            cell = self.batch * cloud_cells + ((self.coords + 1) * strides).sum(dim=1)  # integer matmul is CPU-only
            grid = torch.full((self.num_clouds * cloud_cells,), -1, dtype=torch.int32, device=device)
            grid[cell] = torch.arange(n, dtype=torch.int32, device=device)
            return grid[cell.unsqueeze(0) + (deltas * strides).sum(dim=1).unsqueeze(1)].long()
        sorted_keys, order = torch.sort(self.keys)
        shift = torch.tensor([2 * _AXIS_BITS, _AXIS_BITS, 0], device=device)
        query = self.keys.unsqueeze(0) + (deltas << shift).sum(dim=1).unsqueeze(1)  # (26, N)
        position = torch.searchsorted(sorted_keys, query).clamp_(max=n - 1)
        return torch.where(sorted_keys[position] == query, order[position], -1)

    @cached_property
    def submanifold_map(self) -> KernelMap:
        """Pairs of the 3x3x3 submanifold convolution (27 offsets, x-major, see :class:`KernelMap`):
        output voxel ``o`` receives offset ``k`` from the active voxel at ``coords[o] + delta_k``.
        The centre (offset 13, every voxel onto itself) is the map's identity offset, so only
        neighbour pairs are listed: about 5-8 per voxel on LiDAR scans, of 26 possible.

        The pair set is symmetric: ``i -> o`` at offset ``k`` exactly when ``o -> i`` at ``26 - k``.
        """
        n = len(self)
        neighbours = self._neighbours()  # (26, N): offsets 0..12 and 14..26
        active = neighbours >= 0
        outputs = torch.arange(n, device=self.coords.device).expand_as(neighbours)
        counts = active.sum(dim=1).tolist()
        counts = counts[:13] + [0] + counts[13:]
        bounds = (0, *itertools.accumulate(counts))
        return KernelMap(neighbours[active], outputs[active], bounds, n, n, identity_offset=13)

    @cached_property
    def _downsampled(self) -> tuple[SparseLevel, KernelMap]:
        coarse = self.coords >> 1
        coarse_key = self._key(coarse, self.batch)
        unique_key, parent = torch.unique(coarse_key, sorted=True, return_inverse=True)
        m = unique_key.numel()
        device = self.coords.device
        first = torch.full((m,), len(self), dtype=torch.int64, device=device)
        first.scatter_reduce_(0, parent, torch.arange(len(self), device=device), reduce="amin")
        counts = torch.bincount(parent, minlength=m).unsqueeze(1).to(self.xyz.dtype)
        xyz = torch.zeros((m, 3), dtype=self.xyz.dtype, device=device).index_add_(0, parent, self.xyz) / counts
        cell = self.coords - 2 * coarse
        offset = (cell[:, 0] * 2 + cell[:, 1]) * 2 + cell[:, 2]
        kernel_map = _group_by_offset(offset, torch.arange(len(self), device=device), parent, 8, len(self), m)
        return SparseLevel(coarse[first], self.batch[first], xyz, self.num_clouds), kernel_map

    @property
    def downsampled(self) -> SparseLevel:
        """The next level: voxels of twice the size, ``floor(coords / 2)``, positions averaged."""
        return self._downsampled[0]

    @property
    def downsample_map(self) -> KernelMap:
        """Pairs of the 2x2x2 stride-2 convolution into :attr:`downsampled` (one per input)."""
        return self._downsampled[1]
