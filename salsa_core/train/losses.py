"""The two SALSA training losses.

- Global: triplet loss on squared L2 distances of the global descriptors,
  ``mean(relu(|q - p|^2 - |q - n|^2 + margin))``.
- Local: hardest-contrastive loss (as in FCGF) on corresponding voxels of a query and its
  positive: corresponding features are pulled within ``positive_margin`` (squared L2), and each
  feature's hardest non-corresponding feature in the other cloud is pushed beyond
  ``negative_margin`` (L2), both directions averaged. Candidates spatially near the true match
  (within ``negative_exclusion_radius_m``) are not negatives, nor is any voxel paired with the
  anchor, whatever that radius.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.nn import functional as F

from salsa_core.config.train import LossConfig

_SQRT_EPS = 1e-12  # keeps the sqrt differentiable at zero distance


@dataclass(frozen=True)
class LocalLoss:
    """Terms of the local consistency loss (scalar tensors).

    Attributes:
        total: ``positive + negative_weight * negative``.
        positive: mean hinge on squared distances of corresponding features.
        negative: mean squared hinge on the hardest negative distances, both directions averaged.
        num_pairs: corresponding pairs used.
    """

    total: torch.Tensor
    positive: torch.Tensor
    negative: torch.Tensor
    num_pairs: int


def triplet_loss(query: torch.Tensor, positive: torch.Tensor, negative: torch.Tensor, margin: float) -> torch.Tensor:
    """Mean triplet hinge on squared L2 distances.

    Args:
        query, positive, negative: (B, D) float descriptors (row b forms one triplet).
        margin: margin on squared distances.

    Returns:
        Scalar tensor; 0 when every ``|q - n|^2 >= |q - p|^2 + margin``.
    """
    if not (query.shape == positive.shape == negative.shape) or query.ndim != 2:
        raise ValueError(
            f"query, positive and negative must be (B, D) of one shape, got {tuple(query.shape)}, "
            f"{tuple(positive.shape)}, {tuple(negative.shape)}"
        )
    d_pos = (query - positive).pow(2).sum(dim=1)
    d_neg = (query - negative).pow(2).sum(dim=1)
    return torch.relu(d_pos - d_neg + margin).mean()


def batch_centred(descriptors: torch.Tensor) -> torch.Tensor:
    """(B, D) descriptors minus their batch mean, L2-normalised per row (differentiable).

    Unit descriptors that all lie close to one point differ mostly in directions that this
    brings to unit scale, as PCA whitening does at inference.
    """
    return F.normalize(descriptors - descriptors.mean(dim=0, keepdim=True), dim=1)


def batch_whitened(descriptors: torch.Tensor, whitening: torch.Tensor) -> torch.Tensor:
    """(B, D) descriptors minus their batch mean, projected by a fitted PCA whitening (K, D) and
    L2-normalised per row: (B, K), differentiable.

    Centring on the batch rather than on the PCA's own mean keeps the loss blind to the scale of
    the spread, so the descriptors cannot lower it by all drifting to one point.
    """
    return F.normalize((descriptors - descriptors.mean(dim=0, keepdim=True)) @ whitening.t(), dim=1)


def stacked_triplet_loss(raw: torch.Tensor, config: LossConfig, whitening: torch.Tensor | None = None) -> torch.Tensor:
    """The triplet loss of (3B, D) raw global descriptors stacked as queries, positives, negatives
    (B rows each), compared in ``config.global_space`` with ``config.triplet_margin``."""
    descriptors = global_loss_space(raw, config.global_space, whitening)
    size = descriptors.shape[0] // 3
    return triplet_loss(descriptors[:size], descriptors[size : 2 * size], descriptors[2 * size :], config.triplet_margin)


def global_loss_space(raw: torch.Tensor, space: str, whitening: torch.Tensor | None = None) -> torch.Tensor:
    """(B, D) raw unit global descriptors in the triplet loss's ``space`` (LossConfig.global_space).

    Args:
        raw: the batch's descriptors before PCA.
        space: ``raw`` (as they are), ``centred`` (:func:`batch_centred`) or ``whitened``
            (:func:`batch_whitened` with ``whitening``, the model's (K, D) PCA weight).
    """
    if space == "centred":
        return batch_centred(raw)
    if space == "whitened":
        if whitening is None:
            raise ValueError("global_space 'whitened' needs the model's PCA weight")
        return batch_whitened(raw, whitening)
    if space != "raw":
        raise ValueError(f"unknown global_space {space!r}; use raw, centred or whitened")
    return raw


def _pairwise_distances(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(A, B) L2 distances between rows of a (A, C) and b (B, C), safe to differentiate at 0."""
    squared = (a * a).sum(1, keepdim=True) + (b * b).sum(1).unsqueeze(0) - 2.0 * a @ b.t()
    return squared.clamp_min(_SQRT_EPS).sqrt()


def _hardest_negative_hinge(
    anchors: torch.Tensor,
    anchor_match_xyz: torch.Tensor,
    candidates: torch.Tensor,
    candidate_xyz: torch.Tensor,
    corresponding: torch.Tensor,
    margin: float,
    exclusion_radius_m: float,
) -> torch.Tensor:
    """Mean ``relu(margin - d_hardest)^2`` over anchors that have a valid candidate.

    Args:
        anchors: (P, C) features of one cloud's paired voxels.
        anchor_match_xyz: (P, 3) positions (m) of each anchor's true match in the other cloud.
        candidates: (S, C) features of sampled voxels of the other cloud.
        candidate_xyz: (S, 3) their positions (m), same frame as ``anchor_match_xyz``.
        corresponding: (P, S) bool, True where the candidate is paired with the anchor (never a
            negative, however near or far).
    """
    distances = _pairwise_distances(anchors, candidates)
    near = (torch.cdist(anchor_match_xyz, candidate_xyz) < exclusion_radius_m) | corresponding
    distances = distances.masked_fill(near, float("inf"))
    hardest = distances.min(dim=1).values
    valid = torch.isfinite(hardest)
    if not bool(valid.any()):
        return anchors.sum() * 0.0
    return torch.relu(margin - hardest[valid]).pow(2).mean()


def hardest_contrastive_loss(
    features_a: torch.Tensor,
    xyz_a: torch.Tensor,
    features_b: torch.Tensor,
    xyz_b: torch.Tensor,
    pairs: torch.Tensor,
    config: LossConfig,
    generator: torch.Generator | None = None,
) -> LocalLoss:
    """Local consistency loss between two clouds of one place.

    Args:
        features_a: (Na, C) float local features of cloud a (one row per voxel).
        xyz_a: (Na, 3) float voxel positions of cloud a (m, a's sensor frame).
        features_b: (Nb, C) float local features of cloud b.
        xyz_b: (Nb, 3) float voxel positions of cloud b (m, b's sensor frame).
        pairs: (P, 2) int64 corresponding voxels ``(row in a, row in b)``.
        config: margins, weights and sample sizes.
        generator: CPU generator for the pair and candidate samples (reproducible runs).

    Returns:
        The loss terms; all zero (still connected to the graph) when there is no pair.
    """
    if pairs.numel() == 0:
        zero = (features_a.sum() + features_b.sum()) * 0.0
        return LocalLoss(zero, zero, zero, 0)
    if pairs.ndim != 2 or pairs.shape[1] != 2:
        raise ValueError(f"pairs must be (P, 2) rows (index in a, index in b), got shape {tuple(pairs.shape)}")
    device = features_a.device
    pairs = pairs.to(device)
    num_b = features_b.shape[0]
    pair_keys = pairs[:, 0] * num_b + pairs[:, 1]  # every pair, also those the sample below leaves out
    if pairs.shape[0] > config.max_positive_pairs:
        pairs = pairs[torch.randperm(pairs.shape[0], generator=generator)[: config.max_positive_pairs].to(device)]
    sample_a = torch.randperm(features_a.shape[0], generator=generator)[: config.hard_negative_samples].to(device)
    sample_b = torch.randperm(features_b.shape[0], generator=generator)[: config.hard_negative_samples].to(device)
    anchor_a, anchor_b = features_a[pairs[:, 0]], features_b[pairs[:, 1]]

    corresponding_ab = torch.isin(pairs[:, :1] * num_b + sample_b[None, :], pair_keys)
    corresponding_ba = torch.isin(sample_a[None, :] * num_b + pairs[:, 1:], pair_keys)

    positive = torch.relu((anchor_a - anchor_b).pow(2).sum(dim=1) - config.local_positive_margin).mean()
    negative_ab = _hardest_negative_hinge(
        anchor_a, xyz_b[pairs[:, 1]], features_b[sample_b], xyz_b[sample_b], corresponding_ab,
        config.local_negative_margin, config.negative_exclusion_radius_m,
    )
    negative_ba = _hardest_negative_hinge(
        anchor_b, xyz_a[pairs[:, 0]], features_a[sample_a], xyz_a[sample_a], corresponding_ba,
        config.local_negative_margin, config.negative_exclusion_radius_m,
    )
    negative = 0.5 * (negative_ab + negative_ba)
    return LocalLoss(positive + config.local_negative_weight * negative, positive, negative, int(pairs.shape[0]))
