"""From frame indices to network inputs: preprocessing and augmented triplet batches."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from salsa_core.config.train import AugmentConfig, TrainPreprocessConfig
from salsa_core.descriptor.model import VoxelBatch
from salsa_core.descriptor.preprocess import VoxelizedCloud, voxelize
from salsa_core.geometry import invert_transform
from salsa_core.train.augmentation import augment_cloud
from salsa_core.train.correspondences import voxel_correspondences
from salsa_core.train.datasets import TrainingSet
from salsa_core.train.mining import Triplet

logger = logging.getLogger(__name__)

SEED_LIMIT = 2**31 - 1  # exclusive bound of the per-cloud seeds drawn from a generator


def prepare_cloud(points: np.ndarray, preprocess: TrainPreprocessConfig, seed: int = 0) -> VoxelizedCloud:
    """Crop (when configured), remove the ground and voxelize one scan, as the training config says.

    Args:
        points: (N, 3) float x, y, z in metres, sensor frame.
        preprocess: voxel size, ground height, crop radius and voxel cap.
        seed: seed of the voxel-cap subsample.
    """
    return voxelize(
        points,
        voxel_size_m=preprocess.voxel_size_m,
        ground_height_m=preprocess.ground_height_m,
        max_voxels=preprocess.max_voxels,
        seed=seed,
        crop_radius_m=preprocess.crop_radius_m,
    )


@dataclass(frozen=True)
class TripletBatch:
    """Augmented, voxelized triplets ready for the network.

    Attributes:
        voxels: 3B clouds: queries (0..B-1), then positives (B..2B-1), then negatives (2B..3B-1).
        pairs: B tensors (P_b, 2) int64 of corresponding voxels (row in query b, row in positive b).
        triplets: the B triplets, in order.
    """

    voxels: VoxelBatch
    pairs: tuple[torch.Tensor, ...]
    triplets: tuple[Triplet, ...]

    @property
    def size(self) -> int:
        return len(self.triplets)


def build_triplet_batch(
    training_set: TrainingSet,
    triplets: Sequence[Triplet],
    preprocess: TrainPreprocessConfig,
    augment: AugmentConfig,
    correspondence_radius_m: float,
    rng: np.random.Generator,
    device: torch.device | str = "cpu",
) -> TripletBatch | None:
    """Load, augment and voxelize every cloud of ``triplets``; find query-positive correspondences.

    Triplets with a cloud that has no voxel left are dropped with a warning.

    Returns:
        The batch, or None when no triplet is left.
    """
    kept: list[Triplet] = []
    clouds: list[tuple[VoxelizedCloud, VoxelizedCloud, VoxelizedCloud]] = []
    pairs: list[torch.Tensor] = []
    for triplet in triplets:
        voxelized, rigid = [], []
        for frame in (triplet.query, triplet.positive, triplet.negative):
            augmented = augment_cloud(training_set.load(frame), augment, rng)
            voxelized.append(prepare_cloud(augmented.points, preprocess, int(rng.integers(SEED_LIMIT))))
            rigid.append(augmented.T_augmented_sensor)
        if any(len(cloud) == 0 for cloud in voxelized):
            logger.warning("triplet %s dropped: a cloud has no voxel after preprocessing", triplet)
            continue
        T_query_positive = invert_transform(training_set.poses[triplet.query]) @ training_set.poses[triplet.positive]
        T_qa_pa = rigid[0] @ T_query_positive @ invert_transform(rigid[1])
        found = voxel_correspondences(voxelized[0].points.numpy(), voxelized[1].points.numpy(), T_qa_pa, correspondence_radius_m)
        kept.append(triplet)
        clouds.append((voxelized[0], voxelized[1], voxelized[2]))
        pairs.append(torch.from_numpy(found))
    if not kept:
        return None
    ordered = [c[0] for c in clouds] + [c[1] for c in clouds] + [c[2] for c in clouds]
    return TripletBatch(voxels=VoxelBatch.from_clouds(ordered, device), pairs=tuple(pairs), triplets=tuple(kept))
