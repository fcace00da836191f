"""Global descriptors of training frames, for hard negative mining and the whitening fit, described
in this process or by worker processes.

A worker holds a copy of the caller's model as it is at the call (salsa_core.train.model_workers)
and describes whole batches of clouds as the caller hands them out, so every descriptor is the one
the caller's model gives for that batch. CPU only: a model on CUDA describes every batch in the
caller's process.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from salsa_core.config.train import TrainPreprocessConfig
from salsa_core.descriptor.model import VoxelBatch
from salsa_core.train.batches import prepare_cloud
from salsa_core.train.datasets import TrainingSet
from salsa_core.train.model_workers import model_map, model_workers

logger = logging.getLogger(__name__)


class DescriptionInterrupted(Exception):
    """:func:`describe_frames` was asked to stop before its last frame."""


@dataclass(frozen=True)
class DescribedBatch:
    """The global descriptors of one batch of clouds.

    Attributes:
        present: positions in the batch of the clouds that have a voxel after preprocessing.
        descriptors: (len(present), D) float32 descriptors of those clouds, in that order (CPU).
    """

    present: tuple[int, ...]
    descriptors: torch.Tensor


@torch.no_grad()
def describe_clouds(
    model: nn.Module, clouds: Sequence[np.ndarray], preprocess: TrainPreprocessConfig, device: torch.device | str, whitened: bool
) -> DescribedBatch:
    """Preprocess (``prepare_cloud``) and describe one batch of (N, 3+) sensor-frame clouds (m) with
    ``model`` (SalsaModel interface: VoxelBatch -> SalsaOutput) as it is (the caller sets eval
    mode): raw (pre-PCA) or whitened global descriptors."""
    voxelized = [prepare_cloud(points, preprocess) for points in clouds]
    present = tuple(i for i, cloud in enumerate(voxelized) if len(cloud))
    if not present:
        return DescribedBatch(present, torch.zeros((0, 0)))
    output = model(VoxelBatch.from_clouds([voxelized[i] for i in present], device))
    return DescribedBatch(present, (output.global_descriptor if whitened else output.raw_global).float().cpu())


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
    workers: int = 1,
) -> np.ndarray:
    """Global descriptors of ``frames``, without augmentation, in eval mode.

    ``whitened`` False gives the raw (pre-PCA) descriptors mining and PCA fitting use; True the
    PCA-whitened descriptors the pipeline retrieves with. ``progress``, when given, is the label
    of a progress bar over the frames. ``interrupted``, when given, is asked before each batch is
    handed out; once it says True the description ends with :class:`DescriptionInterrupted`, as it
    does when the workers die while it says True (a SIGTERM to the whole process group reaches
    them with the caller).
    ``workers`` processes describe the batches (0 = one per available core; 1 = this process;
    see :func:`~salsa_core.train.model_workers.model_workers`; always this process on CUDA).

    Frames whose cloud has no voxel get a zero descriptor (squared distance 1 to every unit
    descriptor) and a warning.

    Returns:
        (F, D) float32, row i describes ``frames[i]``; (0, 0) for no frame.

    Raises:
        ValueError: ``frames`` is not empty but none has a voxel after preprocessing, or
            ``workers`` is negative.
        DescriptionInterrupted: ``interrupted`` said True.
        BrokenProcessPool: a worker died while ``interrupted`` (if given) said False.
    """
    frames = np.asarray(frames, dtype=np.int64)
    count = model_workers(workers, len(frames), device)
    if frames.size == 0:
        return np.zeros((0, 0), dtype=np.float32)
    starts = range(0, len(frames), batch_size)

    def batches() -> Iterator[list[np.ndarray]]:
        for start in starts:
            if interrupted is not None and interrupted():
                raise DescriptionInterrupted(f"described {start} of {len(frames)} frames")
            yield [training_set.load(int(f)) for f in frames[start : start + batch_size]]

    rows: list[int] = []
    blocks: list[torch.Tensor] = []
    was_training = model.training
    model.eval()
    bar = tqdm(total=len(frames), desc=progress, unit="scan", leave=False, disable=progress is None)
    try:
        describe = functools.partial(describe_clouds, preprocess=preprocess, device=device, whitened=whitened)
        described = model_map(model, describe, batches(), count)
        for start, batch in zip(starts, described):
            if batch.present:
                blocks.append(batch.descriptors)
                rows.extend(start + i for i in batch.present)
            bar.update(min(batch_size, len(frames) - start))
    except BrokenProcessPool:
        if interrupted is None or not interrupted():
            raise
        raise DescriptionInterrupted(f"the describing workers ended with the stop, after {len(rows)} of {len(frames)} frames") from None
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
