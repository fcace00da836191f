"""Whitening of global descriptors: y = normalize(W (x - mean)).

Two fits: PCA whitening, W = diag(1 / sqrt(lambda)) U^T of the descriptors' covariance; and the
learned (supervised) whitening of Radenovic et al. (TPAMI 2019), fitted on pairs of descriptors
of one place: W = V^T C_S^(-1/2), where C_S is the covariance of the pairs' differences and V the
principal directions of the descriptors once C_S is whitened, so that what varies between
scans of one place is damped and what varies between places is kept.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F


class PcaWhitening(nn.Module):
    """Affine projection to fewer dimensions followed by L2 normalisation (PCA or learned whitening).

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
        x = self._checked(descriptors)
        mean = x.mean(axis=0)
        eigenvalues, eigenvectors = _principal_axes(x - mean, self.weight.shape[0])
        self._store(eigenvectors.T / np.sqrt(np.maximum(eigenvalues, 0.0) + eps)[:, None], mean)
        return self

    @torch.no_grad()
    def fit_learned(self, descriptors: np.ndarray | torch.Tensor, pairs: np.ndarray, shrinkage: float = 1e-3) -> PcaWhitening:
        """Fit the learned whitening on training descriptors and pairs of them that show one place.

        Args:
            descriptors: (S, in_dim) global descriptors before whitening; S > out_dim.
            pairs: (P, 2) int row indices into ``descriptors``, each pair two scans of one place.
            shrinkage: added to the pairs' difference covariance before its inverse square root,
                as a fraction of its mean eigenvalue (regularises directions few pairs span).

        Returns:
            self.

        Raises:
            ValueError: bad shapes, too few descriptors, or no pair.
        """
        x = self._checked(descriptors)
        pairs = np.asarray(pairs, dtype=np.int64)
        if pairs.ndim != 2 or pairs.shape[1] != 2 or len(pairs) == 0:
            raise ValueError(f"the learned whitening needs (P, 2) pairs with P >= 1, got shape {pairs.shape}")
        if pairs.min() < 0 or pairs.max() >= len(x):
            raise ValueError(f"pair indices must lie in [0, {len(x)}), got [{pairs.min()}, {pairs.max()}]")
        differences = x[pairs[:, 0]] - x[pairs[:, 1]]
        within = differences.T @ differences / len(differences)
        within += shrinkage * np.trace(within) / len(within) * np.eye(len(within))
        values, vectors = np.linalg.eigh(within)
        damp = vectors @ np.diag(1.0 / np.sqrt(np.maximum(values, np.finfo(np.float64).tiny))) @ vectors.T
        mean = x.mean(axis=0)
        _, rotation = _principal_axes((x - mean) @ damp, self.weight.shape[0])
        self._store(rotation.T @ damp, mean)
        return self

    def _checked(self, descriptors: np.ndarray | torch.Tensor) -> np.ndarray:
        """(S, in_dim) float64 descriptors with S > out_dim, or ValueError."""
        x = np.asarray(descriptors.detach().cpu() if isinstance(descriptors, torch.Tensor) else descriptors, dtype=np.float64)
        out_dim, in_dim = self.weight.shape
        if x.ndim != 2 or x.shape[1] != in_dim:
            raise ValueError(f"descriptors must be (S, {in_dim}), got {x.shape}")
        if x.shape[0] <= out_dim:
            raise ValueError(f"fitting a {out_dim}-d PCA needs more than {out_dim} descriptors, got {x.shape[0]}")
        return x

    def _store(self, weight: np.ndarray, mean: np.ndarray) -> None:
        """y = W (x - mean) as weight W (out_dim, in_dim) and bias -W mean."""
        self.weight.copy_(torch.from_numpy(weight))
        self.bias.copy_(torch.from_numpy(-weight @ mean))


def _principal_axes(centred: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``count`` largest eigenvalues (count,) and eigenvectors (D, count) of the covariance of (S, D) centred rows."""
    covariance = centred.T @ centred / (len(centred) - 1)
    eigenvalues, eigenvectors = np.linalg.eigh(covariance)
    top = np.argsort(eigenvalues)[::-1][:count]
    return eigenvalues[top], eigenvectors[:, top]
