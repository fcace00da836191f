"""SALSA descriptors of many scans computed by worker processes, batch by batch, in order.

Each worker builds its own ``DescriptorExtractor`` from the caller's extractor's config (the same
weights, views and thread count) and describes whole batches as the caller hands them out, so
every descriptor is the one the caller's extractor gives for that batch, bit for bit. CPU only: an
extractor on CUDA describes every batch in the caller's process. See salsa_core.workers for how
the workers start.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable, Iterator, Sequence

import numpy as np

from salsa_core.config.salsa import SalsaConfig
from salsa_core.descriptor.extractor import DescriptorExtractor
from salsa_core.descriptor.salsa_descriptor import SalsaDescriptor
from salsa_core.workers import ordered_map, resolve_workers, spawn_pool, worker_count

MIN_SCANS_PER_WORKER = 40
"""Scans (each) below which fewer workers are started, or none: a worker's start (torch and the
weights, 1.7 s on this project's CPU) costs about as much as describing 10 scans, a quarter of
this share."""

BATCHES_IN_FLIGHT_PER_WORKER = 2
"""Batches handed out per worker ahead of the one being yielded (the rest stay unread)."""

_extractor: DescriptorExtractor | None = None
"""In a worker: its extractor."""


def describe_batches(
    extractor: DescriptorExtractor, batches: Iterable[Sequence[np.ndarray]], scans: int, workers: int = 1, keep_local: bool = True
) -> Iterator[list[SalsaDescriptor]]:
    """``extractor.compute_batch`` of each of ``batches``, in order, by up to ``workers`` processes.

    Args:
        extractor: the caller's extractor; the workers build theirs from its config.
        batches: lists of (N, 3+) sensor-frame scans (m), read only as workers become free.
        scans: how many scans ``batches`` hold in all (it sets the number of workers).
        workers: the most worker processes (0 = one per available core; 1 = describe here).
        keep_local: keep the keypoints and local features (False: global descriptors only, see
            ``SalsaDescriptor.without_local_features``, which also travel faster).

    Raises:
        EmptyCloudError: a scan has no point left after preprocessing (from whichever process).
        ValueError: ``workers`` is negative.
    """
    count = worker_count(resolve_workers(workers), scans, MIN_SCANS_PER_WORKER)
    if count == 1 or extractor.device.type != "cpu":
        for batch in batches:
            yield _kept(extractor.compute_batch(batch), keep_local)
        return
    with spawn_pool(count, _start_worker, (extractor.config, str(extractor.device))) as pool:
        yield from ordered_map(pool, functools.partial(_describe, keep_local), batches, count * BATCHES_IN_FLIGHT_PER_WORKER)


def _kept(descriptors: list[SalsaDescriptor], keep_local: bool) -> list[SalsaDescriptor]:
    return descriptors if keep_local else [descriptor.without_local_features() for descriptor in descriptors]


def _start_worker(config: SalsaConfig, device: str) -> None:
    global _extractor
    _extractor = DescriptorExtractor(config, device)


def _describe(keep_local: bool, batch: Sequence[np.ndarray]) -> list[SalsaDescriptor]:
    return _kept(_extractor.compute_batch(batch), keep_local)
