"""Benchmark: the training set's model passes (hard negative mining, `salsa fit-pca`, the frozen
backbone's feature cache) in the training process and in worker processes.

Rerun: .venv/bin/python bench/bench_mining.py [--threads 1] [--workers 0] [--views 2]
Renders one training world (demo preset, seed 23, vlp16, every 6th sweep: 300 frames), then, with
the shipped weights and their preprocessing, on each of its frames:
- describes them as a mining pass does (raw descriptors, batches of 16);
- caches the backbone's local features of --views views each (frozen_backbone, no augmentation
  beyond the recipe defaults);
each once in this process at --threads torch threads (the training recipes use 1) and once by
--workers processes (0 = one per core). Prints the times, their ratios and whether the results are
the same bit for bit; nothing is asserted.
OMP_WAIT_POLICY defaults to PASSIVE here, set before torch is imported; rerun with
OMP_WAIT_POLICY=ACTIVE to see the difference when the cores are shared.
"""

from __future__ import annotations

import argparse

import salsa_core  # noqa: F401  before numpy and torch: it sets OMP_WAIT_POLICY=PASSIVE before OpenMP loads
import time
from collections.abc import Callable

import numpy as np
import torch

from salsa_core.config.train import TrainConfig, TrainPreprocessConfig
from salsa_core.descriptor.extractor import SHIPPED_WEIGHTS
from salsa_core.train.checkpoint import load_model_weights
from salsa_core.train.feature_cache import cache_local_features
from salsa_core.train.frame_descriptors import describe_frames
from salsa_core.train.model_workers import model_workers
from salsa_core.train.sources import build_training_set

MINING_BATCH = 16
SOURCE = {"kind": "sim", "preset": "demo", "seed": 23, "sensor": "vlp16", "step": 6}


def timed(label: str, frames: int, run: Callable[[int], object], workers: int) -> list:
    """``run(1)`` and ``run(workers)``, each timed and printed; returns both results."""
    results, seconds = [], []
    for count in (1, workers):
        start = time.perf_counter()
        results.append(run(count))
        seconds.append(time.perf_counter() - start)
    print(
        f"{label}: {seconds[0]:.1f} s in this process, {seconds[1]:.1f} s with {workers} workers for {frames} frames "
        f"({1e3 * seconds[0] / frames:.0f} / {1e3 * seconds[1] / frames:.0f} ms per frame; ratio {seconds[0] / seconds[1]:.2f}x)"
    )
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="torch threads of this process")
    parser.add_argument("--workers", type=int, default=0, help="workers (0 = one per core)")
    parser.add_argument("--views", type=int, default=2, help="cached views per frame")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    training_set = build_training_set(TrainConfig.model_validate({"data": [SOURCE]}))
    frames = len(training_set)
    loaded = load_model_weights(SHIPPED_WEIGHTS)
    preprocess = TrainPreprocessConfig.model_validate(loaded.metadata.preprocess)
    workers = model_workers(args.workers, frames, "cpu")

    def describe(count: int) -> np.ndarray:
        return describe_frames(loaded.model, training_set, np.arange(frames), preprocess, MINING_BATCH, workers=count)

    here, pooled = timed("mining descriptors", frames, describe, workers)
    print(f"  the same descriptors bit for bit: {np.array_equal(here, pooled)}")
    config = TrainConfig.model_validate({"preprocess": preprocess.model_dump(), "frozen_backbone": {"enabled": True, "views": args.views}})

    def cache(count: int):
        return cache_local_features(loaded.model, training_set, config, workers=count)

    here, pooled = timed(f"frozen-backbone cache, {args.views} views", frames, cache, workers)
    same = all(torch.equal(a, b) for view_a, view_b in zip(here.views, pooled.views) for a, b in zip(view_a, view_b))
    print(f"  the same features bit for bit: {same}")
    print(f"rerun: .venv/bin/python bench/bench_mining.py --threads {args.threads} --workers {args.workers} --views {args.views}")


if __name__ == "__main__":
    main()
