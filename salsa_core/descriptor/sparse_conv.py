"""Sparse 3D convolutions in plain PyTorch.

Submanifold convolutions gather each voxel's 27 neighbourhood into one row and do a single
matrix product; the strided convolution and its inverse (one pair per fine voxel) gather,
multiply per kernel offset and index_add.

Weights are stored as (K, C_in, C_out) with K the kernel cells in x-major order (see
:class:`~salsa_core.descriptor.sparse_tensor.KernelMap`); the released SALSA (spconv) layout
(C_out, kx, ky, kz, C_in) maps to it by ``w.permute(1, 2, 3, 4, 0).reshape(K, C_in, C_out)``.
Features are (N, C) float tensors, one row per active voxel, in the order of their level.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from salsa_core.descriptor.sparse_tensor import KernelMap, SparseLevel


def _gather_matmul_scatter(features: torch.Tensor, weight: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
    """``out[o] = sum over pairs (i, o, k) of features[i] @ weight[k]``.

    Args:
        features: (num_in, C_in) float.
        weight: (K, C_in, C_out) float.
        kernel_map: the pairs.

    Returns:
        (num_out, C_out) float.
    """
    gathered = features.index_select(0, kernel_map.in_index)
    products = gathered.new_empty((gathered.shape[0], weight.shape[2]))
    for k in range(weight.shape[0]):
        start, end = kernel_map.bounds[k], kernel_map.bounds[k + 1]
        if end > start:
            torch.mm(gathered[start:end], weight[k], out=products[start:end])
    out = features.new_zeros((kernel_map.num_out, weight.shape[2]))
    return out.index_add_(0, kernel_map.out_index, products)


class _KernelMapConvolution(torch.autograd.Function):
    """Sparse convolution over precomputed pairs; backward reuses the same pairs, transposed."""

    @staticmethod
    def forward(ctx, features: torch.Tensor, weight: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
        ctx.save_for_backward(features, weight)
        ctx.kernel_map = kernel_map
        return _gather_matmul_scatter(features, weight, kernel_map)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_output: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None, None]:
        features, weight = ctx.saved_tensors
        kernel_map: KernelMap = ctx.kernel_map
        grad_output = grad_output.contiguous()
        grad_features = grad_weight = None
        if ctx.needs_input_grad[0]:
            grad_features = _gather_matmul_scatter(grad_output, weight.transpose(1, 2), kernel_map.transposed)
        if ctx.needs_input_grad[1]:
            grad_weight = torch.zeros_like(weight)
            for k in range(weight.shape[0]):
                start, end = kernel_map.bounds[k], kernel_map.bounds[k + 1]
                if end > start:
                    inputs = features.index_select(0, kernel_map.in_index[start:end])
                    grads = grad_output.index_select(0, kernel_map.out_index[start:end])
                    torch.mm(inputs.t(), grads, out=grad_weight[k])
        return grad_features, grad_weight, None


def sparse_convolution(features: torch.Tensor, weight: torch.Tensor, kernel_map: KernelMap) -> torch.Tensor:
    """Apply ``weight`` (K, C_in, C_out) to ``features`` (num_in, C_in) along ``kernel_map``.

    Returns:
        (num_out, C_out) features of the output voxels.
    """
    if weight.shape[0] != kernel_map.kernel_volume:
        raise ValueError(f"weight has {weight.shape[0]} kernel cells but the map has {kernel_map.kernel_volume}")
    if features.shape[0] != kernel_map.num_in:
        raise ValueError(f"features have {features.shape[0]} rows but the map expects {kernel_map.num_in} input voxels")
    return _KernelMapConvolution.apply(features, weight, kernel_map)


_COLUMN_CHUNK_VALUES = 1 << 21  # gathered neighbourhood values per chunk (8 MB of float32)


def _row_chunks(table: torch.Tensor, channels: int) -> list[tuple[int, int]]:
    """Row ranges of ``table`` whose gathered neighbourhoods hold ``_COLUMN_CHUNK_VALUES`` values
    at most: small enough to be reused by the allocator instead of being mapped afresh (and
    faulted in page by page) for every convolution."""
    rows = max(1, _COLUMN_CHUNK_VALUES // (table.shape[1] * channels))
    return [(start, min(start + rows, table.shape[0])) for start in range(0, table.shape[0], rows)]


def _padded(features: torch.Tensor) -> torch.Tensor:
    """(N, C) -> (N + 1, C) with a zero row at N (what a missing neighbour reads)."""
    return torch.cat([features, features.new_zeros((1, features.shape[1]))])


def _columns(padded: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """(R, K C): the padded features of each row's K kernel neighbours side by side."""
    return padded.index_select(0, table.flatten()).view(table.shape[0], -1)


def _table_product(features: torch.Tensor, table: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """``columns(features) @ weight`` for (N, C_in) features, an (N, K) table and a (K C_in, C_out)
    weight, gathered chunk by chunk."""
    padded = _padded(features)
    out = features.new_empty((table.shape[0], weight.shape[1]))
    for start, end in _row_chunks(table, features.shape[1]):
        torch.mm(_columns(padded, table[start:end]), weight, out=out[start:end])
    return out


class _SubmanifoldConvolution(torch.autograd.Function):
    """3x3x3 submanifold convolution as matrix products over gathered neighbourhoods.

    ``out = columns(x) @ W.reshape(27 C_in, C_out)``. The table is symmetric (offset k of o is i
    exactly when offset 26 - k of i is o), so the input gradient is the same product on the
    output gradient with the kernel flipped and transposed. Columns are gathered in chunks, and
    again in the backward pass instead of being kept (27 times the features' memory).
    """

    @staticmethod
    def forward(ctx, features: torch.Tensor, weight: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(features, weight, table)
        return _table_product(features, table, weight.reshape(-1, weight.shape[2]))

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_output: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None, None]:
        features, weight, table = ctx.saved_tensors
        grad_output = grad_output.contiguous()
        grad_features = grad_weight = None
        if ctx.needs_input_grad[0]:
            flipped = weight.flip(0).transpose(1, 2).reshape(-1, weight.shape[1])  # (27 C_out, C_in)
            grad_features = _table_product(grad_output, table, flipped)
        if ctx.needs_input_grad[1]:
            padded = _padded(features)
            grad_weight = features.new_zeros((weight.shape[0] * weight.shape[1], weight.shape[2]))
            for start, end in _row_chunks(table, features.shape[1]):
                grad_weight.addmm_(_columns(padded, table[start:end]).t(), grad_output[start:end])
            grad_weight = grad_weight.view_as(weight)
        return grad_features, grad_weight, None


def submanifold_convolution(features: torch.Tensor, weight: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """Apply ``weight`` (27, C_in, C_out) to ``features`` (N, C_in) on the voxels of ``table``
    (see :attr:`~salsa_core.descriptor.sparse_tensor.SparseLevel.submanifold_table`).

    Returns:
        (N, C_out) features at the same voxels.
    """
    if weight.shape[0] != table.shape[1]:
        raise ValueError(f"weight has {weight.shape[0]} kernel cells but the table has {table.shape[1]}")
    if features.shape[0] != table.shape[0]:
        raise ValueError(f"features have {features.shape[0]} rows but the table has {table.shape[0]} voxels")
    return _SubmanifoldConvolution.apply(features, weight, table)


class _SparseConvBase(nn.Module):
    """A bias-free sparse convolution weight (K, C_in, C_out), initialised like ``nn.Conv3d``."""

    def __init__(self, in_channels: int, out_channels: int, kernel_volume: int) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.weight = nn.Parameter(torch.empty(kernel_volume, in_channels, out_channels))
        bound = 1.0 / math.sqrt(in_channels * kernel_volume)
        nn.init.uniform_(self.weight, -bound, bound)

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_cells={self.weight.shape[0]}"


class SubMConv3d(_SparseConvBase):
    """Submanifold convolution (kernel 3, or 1 for a per-voxel linear map): outputs at the inputs' voxels."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3) -> None:
        if kernel_size not in (1, 3):
            raise ValueError(f"kernel_size must be 1 or 3, got {kernel_size}")
        super().__init__(in_channels, out_channels, kernel_size**3)

    def forward(self, features: torch.Tensor, level: SparseLevel) -> torch.Tensor:
        """(N, C_in) -> (N, C_out) on the voxels of ``level``."""
        if self.weight.shape[0] == 1:
            return features @ self.weight[0]
        return submanifold_convolution(features, self.weight, level.submanifold_table)


class SparseConv3d(_SparseConvBase):
    """Kernel 2, stride 2 convolution from ``level`` to ``level.downsampled``."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__(in_channels, out_channels, 8)

    def forward(self, features: torch.Tensor, level: SparseLevel) -> torch.Tensor:
        """(N, C_in) on ``level`` -> (N_coarse, C_out) on ``level.downsampled``."""
        return sparse_convolution(features, self.weight, level.downsample_map)


class SparseInverseConv3d(_SparseConvBase):
    """Inverse of :class:`SparseConv3d`: from ``level.downsampled`` back to the voxels of ``level``."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__(in_channels, out_channels, 8)

    def forward(self, features: torch.Tensor, level: SparseLevel) -> torch.Tensor:
        """(N_coarse, C_in) on ``level.downsampled`` -> (N, C_out) on ``level``."""
        return sparse_convolution(features, self.weight, level.downsample_map.transposed)
