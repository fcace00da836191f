"""PCA whitening of global descriptors: y = normalize(W (x - mean)), W = diag(1 / sqrt(lambda)) U^T."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F


class PcaWhitening(nn.Module):
    """Affine projection to fewer dimensions followed by L2 normalisation.

    The weight (out_dim, in_dim) and bias (out_dim,) are fitted, not trained (no gradient).
    Until :meth:`fit` is used the projection is a random orthonormal one with zero bias, which
    keeps distances between descriptors roughly proportional.
    """

    def __init__(self, in_dim: int = 512, out_dim: int = 256) -> None:
        super().__init__()
        if out_dim > in_dim:
            raise ValueError(f"PCA output size {out_dim} exceeds its input size {in_dim}")
        self.weight = nn.Parameter(torch.linalg.qr(torch.randn(in_dim, out_dim)).Q.t().contiguous(), requires_grad=False)
        self.bias = nn.Parameter(torch.zeros(out_dim), requires_grad=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, in_dim) -> (B, out_dim) unit-norm."""
        return F.normalize(F.linear(x, self.weight, self.bias), dim=1)

    @torch.no_grad()
    def fit(self, descriptors: np.ndarray | torch.Tensor, eps: float = 1e-9) -> PcaWhitening:
        """Fit the whitening on training descriptors and store it in this module.

        Args:
            descriptors: (S, in_dim) global descriptors before PCA; S > out_dim.
            eps: added to each eigenvalue before the inverse square root.

        Returns:
            self.
        """
        x = np.asarray(descriptors.detach().cpu() if isinstance(descriptors, torch.Tensor) else descriptors, dtype=np.float64)
        out_dim, in_dim = self.weight.shape
        if x.ndim != 2 or x.shape[1] != in_dim:
            raise ValueError(f"descriptors must be (S, {in_dim}), got {x.shape}")
        if x.shape[0] <= out_dim:
            raise ValueError(f"fitting a {out_dim}-d PCA needs more than {out_dim} descriptors, got {x.shape[0]}")
        mean = x.mean(axis=0)
        centred = x - mean
        covariance = centred.T @ centred / (x.shape[0] - 1)
        eigenvalues, eigenvectors = np.linalg.eigh(covariance)
        top = np.argsort(eigenvalues)[::-1][:out_dim]
        weight = eigenvectors[:, top].T / np.sqrt(np.maximum(eigenvalues[top], 0.0) + eps)[:, None]
        self.weight.copy_(torch.from_numpy(weight))
        self.bias.copy_(torch.from_numpy(-weight @ mean))
        return self
