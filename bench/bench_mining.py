"""Benchmark: describing training frames (hard negative mining, `salsa fit-pca`) in the training
process and in worker processes.

Rerun: .venv/bin/python bench/bench_mining.py [--frames 300] [--threads 1] [--workers 0]
Renders one training world (demo preset, seed 23, vlp16, every 6th sweep), then describes its first
--frames frames with the shipped weights' preprocessing as a mining pass does (raw descriptors,
batches of 16): once in this process at --threads torch threads (the training recipes use 1),
once by --workers processes (0 = one per core). Prints both times, their ratio and whether the
descriptors are the same bit for bit; nothing is asserted.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from salsa_core.config.train import TrainConfig, TrainPreprocessConfig
from salsa_core.descriptor.extractor import SHIPPED_WEIGHTS
from salsa_core.train.checkpoint import load_model_weights
from salsa_core.train.frame_descriptors import MIN_FRAMES_PER_WORKER, describe_frames
from salsa_core.train.sources import build_training_set
from salsa_core.workers import resolve_workers, worker_count

MINING_BATCH = 16
SOURCE = {"kind": "sim", "preset": "demo", "seed": 23, "sensor": "vlp16", "step": 6}


def timed_description(model, training_set, frames, preprocess, workers: int) -> tuple[np.ndarray, float]:
    """The raw descriptors of ``frames`` and the seconds they took."""
    start = time.perf_counter()
    descriptors = describe_frames(model, training_set, frames, preprocess, MINING_BATCH, workers=workers)
    return descriptors, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--threads", type=int, default=1, help="torch threads of this process")
    parser.add_argument("--workers", type=int, default=0, help="describe workers (0 = one per core)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    training_set = build_training_set(TrainConfig.model_validate({"data": [SOURCE]}))
    frames = np.arange(min(args.frames, len(training_set)))
    loaded = load_model_weights(SHIPPED_WEIGHTS)
    preprocess = TrainPreprocessConfig.model_validate(loaded.metadata.preprocess)
    workers = worker_count(resolve_workers(args.workers), len(frames), MIN_FRAMES_PER_WORKER)
    here, here_s = timed_description(loaded.model, training_set, frames, preprocess, 1)
    pooled, pooled_s = timed_description(loaded.model, training_set, frames, preprocess, workers)
    for label, seconds in (("this process", here_s), (f"{workers} workers", pooled_s)):
        print(f"{label}: {seconds:.1f} s for {len(frames)} frames ({1e3 * seconds / len(frames):.0f} ms per frame)")
    print(f"ratio {here_s / pooled_s:.2f}x; the same descriptors bit for bit: {np.array_equal(here, pooled)}")
    print(f"rerun: .venv/bin/python bench/bench_mining.py --frames {args.frames} --threads {args.threads} --workers {args.workers}")


if __name__ == "__main__":
    main()
