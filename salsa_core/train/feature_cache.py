"""Training the aggregator alone: local features of a frozen backbone, computed once per view.

With the backbone frozen, a frame's local features depend only on its (augmented) cloud, so they
are computed once: view 0 is the scan as seen (mining describes it), views 1.. are independently
augmented copies (each training cloud is one of its frame's views). An aggregator step on cached
features costs about 1/29 of a full training step per cloud (bench/bench_train.py), so one CPU
trains the global head for many epochs.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from salsa_core.config.train import TrainConfig
from salsa_core.descriptor.model import VoxelBatch
from salsa_core.train.augmentation import augment_cloud
from salsa_core.train.batches import SEED_LIMIT, prepare_cloud
from salsa_core.train.datasets import TrainingSet
from salsa_core.train.frame_descriptors import rows_into_frames
from salsa_core.train.losses import stacked_triplet_loss
from salsa_core.train.mining import Triplet
from salsa_core.train.model_workers import model_map, model_workers

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class LocalFeatureCache:
    """Local features of every frame of a training set, per view.

    Attributes:
        views: ``views[v][f]`` is the (N, D) float16 local features of view v of frame f, one row
            per voxel (on the CPU); (0, D) when that view's cloud has no voxel. View 0 is the
            scan as seen.
    """

    views: tuple[tuple[torch.Tensor, ...], ...]

    @property
    def num_views(self) -> int:
        return len(self.views)

    @property
    def num_frames(self) -> int:
        return len(self.views[0])


@torch.no_grad()
def frame_views(model: nn.Module, frame: tuple[int, np.ndarray], config: TrainConfig, device: torch.device | str = "cpu") -> list[torch.Tensor]:
    """The backbone's local features of one frame's views (see :func:`cache_local_features`).

    Args:
        model: a model with the SalsaModel interface, in the mode to use (eval).
        frame: (frame index, (N, 3) float sensor-frame points in metres).
        config: ``frozen_backbone.views``, ``augment``, ``preprocess`` and ``seed``.
        device: where the backbone runs.

    Returns:
        Per view, (N_v, D) float16 features on the CPU; (0, D) for a view without voxels.
    """
    index, points = frame
    features = []
    for view in range(config.frozen_backbone.views):
        rng = np.random.default_rng([config.seed, index, view])
        cloud_points = points if view == 0 else augment_cloud(points, config.augment, rng).points
        cloud = prepare_cloud(cloud_points, config.preprocess, int(rng.integers(SEED_LIMIT)))
        if len(cloud) == 0:
            features.append(torch.zeros((0, model.aggregator.pooling.queries.shape[1]), dtype=torch.float16))
        else:
            features.append(model.local_features(VoxelBatch.from_clouds([cloud], device)).to("cpu", torch.float16))
    return features


def cache_local_features(
    model: nn.Module, training_set: TrainingSet, config: TrainConfig, device: torch.device | str = "cpu", progress: bool = False, workers: int = 1
) -> LocalFeatureCache:
    """Run the model's backbone (``model.local_features``, eval mode) on every frame's views.

    View v > 0 of a frame is augmented by ``config.augment`` with a generator seeded from
    ``(config.seed, frame, v)``, so a resumed run caches the same views, and so does any number
    of workers.

    Args:
        model: a model with the SalsaModel interface (``local_features(VoxelBatch)``).
        training_set: the frames.
        config: ``frozen_backbone.views``, ``augment`` and ``preprocess``.
        device: where the backbone runs.
        progress: show a progress bar over the frames.
        workers: processes that run the backbone on the CPU (0 = one per core; see
            :func:`~salsa_core.train.model_workers.model_workers`).

    Raises:
        ValueError: ``workers`` is negative.
    """
    count = model_workers(workers, len(training_set), device)
    was_training = model.training
    model.eval()
    views: list[list[torch.Tensor]] = [[] for _ in range(config.frozen_backbone.views)]
    frames = ((frame, training_set.load(frame)) for frame in range(len(training_set)))
    try:
        cached = model_map(model, functools.partial(frame_views, config=config, device=device), frames, count)
        for frame_features in tqdm(cached, total=len(training_set), desc="cache local features", unit="scan", disable=not progress):
            for view, features in zip(views, frame_features, strict=True):
                view.append(features)
    finally:
        model.train(was_training)
    empty = sum(len(features) == 0 for view in views for features in view)
    if empty:
        logger.warning("%d cached views have no voxel after preprocessing; triplets drawing them are skipped", empty)
    return LocalFeatureCache(tuple(tuple(v) for v in views))


def _stack(cache: LocalFeatureCache, picks: Sequence[tuple[int, int]], device: torch.device | str) -> tuple[torch.Tensor, list[int]]:
    """(view, frame) picks -> their features concatenated (float32 on ``device``) and the cloud sizes."""
    clouds = [cache.views[view][frame] for view, frame in picks]
    return torch.cat(clouds).to(device, torch.float32), [len(c) for c in clouds]


@torch.no_grad()
def describe_cached(aggregator: nn.Module, cache: LocalFeatureCache, frames: np.ndarray, batch_size: int, device: torch.device | str = "cpu") -> np.ndarray:
    """(F, D) float32 raw global descriptors of view 0 of ``frames`` (eval mode); zero rows for
    frames without voxels, as :func:`salsa_core.train.frame_descriptors.describe_frames` gives."""
    frames = np.asarray(frames, dtype=np.int64)
    rows = [i for i, frame in enumerate(frames) if len(cache.views[0][int(frame)])]
    was_training = aggregator.training
    aggregator.eval()
    try:
        blocks = [
            aggregator(*_stack(cache, [(0, int(frames[i])) for i in rows[s : s + batch_size]], device)).float().cpu()
            for s in range(0, len(rows), batch_size)
        ]
    finally:
        aggregator.train(was_training)
    return rows_into_frames(len(frames), rows, blocks)


def draw_views(triplet: Triplet, num_views: int, rng: np.random.Generator) -> tuple[int, int, int]:
    """Views of a triplet's query, positive and negative, each uniform; a self positive
    (positive == query) gets another view than its query's.

    Raises:
        ValueError: a self positive with a single cached view.
    """
    query, positive, negative = (int(v) for v in rng.integers(num_views, size=3))
    if triplet.positive == triplet.query:
        if num_views < 2:
            raise ValueError("a self positive needs at least 2 cached views; raise frozen_backbone.views")
        positive = (query + 1 + int(rng.integers(num_views - 1))) % num_views
    return query, positive, negative


CachedPick = tuple[tuple[int, int], tuple[int, int], tuple[int, int]]
"""A triplet's clouds as cached ``(view, frame)`` of its query, positive and negative."""


def draw_cached_triplets(cache: LocalFeatureCache, triplets: Sequence[Triplet], rng: np.random.Generator) -> list[CachedPick]:
    """One drawn view per cloud of each triplet (:func:`draw_views`); triplets with a view that has
    no voxel are left out."""
    picks: list[CachedPick] = []
    for triplet in triplets:
        views = draw_views(triplet, cache.num_views, rng)
        chosen = tuple(zip(views, (triplet.query, triplet.positive, triplet.negative)))
        if all(len(cache.views[v][f]) for v, f in chosen):
            picks.append(chosen)
    return picks


def cached_picks_loss(
    aggregator: nn.Module,
    cache: LocalFeatureCache,
    picks: Sequence[CachedPick],
    config: TrainConfig,
    whitening: torch.Tensor | None = None,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """The triplet loss (scalar tensor, for backward) of at least one drawn triplet
    (:func:`draw_cached_triplets`), in ``config.loss.global_space``."""
    ordered = [p[0] for p in picks] + [p[1] for p in picks] + [p[2] for p in picks]
    return stacked_triplet_loss(aggregator(*_stack(cache, ordered, device)), config.loss, whitening)


def cached_triplet_loss(
    aggregator: nn.Module,
    cache: LocalFeatureCache,
    triplets: Sequence[Triplet],
    config: TrainConfig,
    rng: np.random.Generator,
    whitening: torch.Tensor | None = None,
    device: torch.device | str = "cpu",
) -> torch.Tensor | None:
    """The triplet loss of ``triplets`` on one drawn view per cloud, in ``config.loss.global_space``.

    Triplets with a view that has no voxel are skipped.

    Returns:
        A scalar tensor (for backward), or None when no triplet is left.
    """
    picks = draw_cached_triplets(cache, triplets, rng)
    return cached_picks_loss(aggregator, cache, picks, config, whitening, device) if picks else None
