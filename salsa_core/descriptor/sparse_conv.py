"""Sparse 3D convolutions in plain PyTorch.

Every convolution runs over a precomputed :class:`~salsa_core.descriptor.sparse_tensor.KernelMap`
of (input, output, kernel offset) pairs: gather the inputs, one matrix product per offset,
index_add into the outputs. A submanifold convolution applies its centre offset as one dense
product and lists only the active neighbour pairs (about 5-8 per voxel of 26 on LiDAR scans),
so its cost follows the occupied neighbours rather than the full 3x3x3 kernel.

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
    """``out[o] = sum over pairs (i, o, k) of features[i] @ weight[k]``, plus
    ``features @ weight[identity_offset]`` when the map has an identity offset.

    Args:
        features: (num_in, C_in) float.
        weight: (K, C_in, C_out) float.
        kernel_map: the pairs.

    Returns:
        (num_out, C_out) float.
    """
    if kernel_map.identity_offset is None:
        out = features.new_zeros((kernel_map.num_out, weight.shape[2]))
    else:
        out = features @ weight[kernel_map.identity_offset]
    if kernel_map.in_index.numel() == 0:
        return out
    gathered = features.index_select(0, kernel_map.in_index)
    products = gathered.new_empty((gathered.shape[0], weight.shape[2]))
    for k in range(weight.shape[0]):
        start, end = kernel_map.bounds[k], kernel_map.bounds[k + 1]
        if end > start:
            torch.mm(gathered[start:end], weight[k], out=products[start:end])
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
            if kernel_map.identity_offset is not None:
                torch.mm(features.t(), grad_output, out=grad_weight[kernel_map.identity_offset])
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
        return sparse_convolution(features, self.weight, level.submanifold_map)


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
