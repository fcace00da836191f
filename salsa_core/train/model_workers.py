"""A function of the caller's model mapped over items by worker processes, each holding a copy of
the model as it is at the call (pickled once per worker start, in eval mode).

Used to describe training frames (salsa_core.train.frame_descriptors) and to cache a frozen
backbone's local features (salsa_core.train.feature_cache) on the CPU. See salsa_core.workers for
how the workers start.
"""

from __future__ import annotations

import functools
import pickle
from collections.abc import Callable, Iterable, Iterator
from typing import TypeVar

import torch
from torch import nn

from salsa_core.workers import ordered_map, resolve_workers, spawn_pool, worker_count

T = TypeVar("T")
R = TypeVar("R")

MIN_FRAMES_PER_WORKER = 40
"""Frames (each) below which fewer workers are started, or none: a worker's start (torch and the
model) costs about as much as describing 10 frames (salsa_core.descriptor.describe_pool measured
1.7 s for the pipeline's extractor), a quarter of this share."""

ITEMS_IN_FLIGHT_PER_WORKER = 2
"""Items handed out per worker ahead of the one being yielded (the rest stay unread)."""

_model: nn.Module | None = None
"""In a worker: its copy of the caller's model."""


def model_workers(workers: int, frames: int, device: torch.device | str) -> int:
    """Processes for model work on ``frames`` frames: ``workers`` (0 = one per available core), at
    most one per :data:`MIN_FRAMES_PER_WORKER` frames, and 1 (this process) for a model on CUDA.

    Raises:
        ValueError: ``workers`` is negative.
    """
    count = worker_count(resolve_workers(workers), frames, MIN_FRAMES_PER_WORKER)
    return count if torch.device(device).type == "cpu" else 1


def model_map(model: nn.Module, function: Callable[[nn.Module, T], R], items: Iterable[T], workers: int) -> Iterator[R]:
    """``function(model, item)`` for each of ``items``, in order: in this process when ``workers``
    is 1, else by ``workers`` processes (each with ``torch.get_num_threads() // workers`` threads,
    at least 1). ``function`` must be picklable (a module-level function, or a partial of one) and
    must not change the model; the caller sets the model's mode (workers use eval mode)."""
    if workers == 1:
        for item in items:
            yield function(model, item)
        return
    threads = max(1, torch.get_num_threads() // workers)
    with spawn_pool(workers, _start_worker, (pickle.dumps(model), threads)) as pool:
        yield from ordered_map(pool, functools.partial(_apply, function), items, workers * ITEMS_IN_FLIGHT_PER_WORKER)


def _start_worker(pickled_model: bytes, threads: int) -> None:
    global _model
    torch.set_num_threads(threads)
    _model = pickle.loads(pickled_model).eval()


def _apply(function: Callable[[nn.Module, T], R], item: T) -> R:
    return function(_model, item)
