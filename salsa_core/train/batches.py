"""From frame indices to network inputs: preprocessing, augmented triplet batches, mining descriptors."""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from salsa_core.config.train import AugmentConfig, TrainPreprocessConfig
from salsa_core.descriptor.model import SalsaOutput, VoxelBatch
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


def forward_clouds(model: nn.Module, clouds: Sequence[VoxelizedCloud], device: torch.device | str) -> SalsaOutput:
    """Run ``model`` (SalsaModel interface: VoxelBatch -> SalsaOutput) on voxelized clouds."""
    return model(VoxelBatch.from_clouds(clouds, device))


class DescriptionInterrupted(Exception):
    """:func:`describe_frames` was asked to stop before its last frame."""


@torch.no_grad()
def describe_frames(
    model: nn.Module,
    training_set: TrainingSet,
    frames: np.ndarray,
    preprocess: TrainPreprocessConfig,
    batch_size: int,
    device: torch.device | str = "cpu",
    whitened: bool = False,
    progress: str | None = None,
    interrupted: Callable[[], bool] | None = None,
) -> np.ndarray:
    """Global descriptors of ``frames``, without augmentation, in eval mode.

    ``whitened`` False gives the raw (pre-PCA) descriptors mining and PCA fitting use; True the
    PCA-whitened descriptors the pipeline retrieves with. ``progress``, when given, is the label
    of a progress bar over the frames. ``interrupted``, when given, is asked before each batch;
    once it says True the description ends with :class:`DescriptionInterrupted`.

    Frames whose cloud has no voxel get a zero descriptor (squared distance 1 to every unit
    descriptor) and a warning.

    Returns:
        (F, D) float32, row i describes ``frames[i]``; (0, 0) for no frame.

    Raises:
        ValueError: ``frames`` is not empty but none has a voxel after preprocessing.
        DescriptionInterrupted: ``interrupted`` said True.
    """
    frames = np.asarray(frames, dtype=np.int64)
    if frames.size == 0:
        return np.zeros((0, 0), dtype=np.float32)
    rows: list[int] = []
    blocks: list[torch.Tensor] = []
    was_training = model.training
    model.eval()
    bar = tqdm(total=len(frames), desc=progress, unit="scan", leave=False, disable=progress is None)
    try:
        for start in range(0, len(frames), batch_size):
            if interrupted is not None and interrupted():
                raise DescriptionInterrupted(f"described {start} of {len(frames)} frames")
            clouds = [prepare_cloud(training_set.load(int(f)), preprocess) for f in frames[start : start + batch_size]]
            present = [i for i, cloud in enumerate(clouds) if len(cloud)]
            if present:
                output = forward_clouds(model, [clouds[i] for i in present], device)
                blocks.append((output.global_descriptor if whitened else output.raw_global).float().cpu())
                rows.extend(start + i for i in present)
            bar.update(len(clouds))
    finally:
        bar.close()
        model.train(was_training)
    if rows and len(rows) < len(frames):
        logger.warning("%d frames have no voxel after preprocessing; they get zero descriptors", len(frames) - len(rows))
    return rows_into_frames(len(frames), rows, blocks)


def rows_into_frames(num_frames: int, rows: Sequence[int], blocks: Sequence[torch.Tensor]) -> np.ndarray:
    """(num_frames, D) float32 descriptors: the rows of ``blocks`` (concatenated, (len(rows), D))
    at the positions ``rows``, zeros for the frames without a voxel.

    Raises:
        ValueError: no frame had a voxel (``rows`` is empty).
    """
    if not rows:
        raise ValueError(f"none of {num_frames} frames has a voxel after preprocessing; check ground_height_m and crop_radius_m")
    described = torch.cat(list(blocks)).numpy()
    descriptors = np.zeros((num_frames, described.shape[1]), dtype=np.float32)
    descriptors[list(rows)] = described
    return descriptors
