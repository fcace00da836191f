"""Benchmark: SALSA training step cost (forward + backward + losses) per cloud, to size a run.

Rerun: .venv/bin/python bench/bench_train.py [--threads 2] [--repeats 3] [--max-voxels 4000 8000 0]
       [--crop 50] [--model '{"channels": [16, 32, 64]}'] [--device cuda]
Uses the KITTI 00 scans of ../shared/data (a triplet: scans 94, 95 and 198) when present, else a
random cloud. Prints medians (ms) over the repeats; nothing is asserted. max-voxels 0 = no cap.
Each line is followed by the same step with the backbone frozen (frozen_backbone.enabled): the
one-off cost of caching a view's local features, and the aggregator's step on cached features.
OMP_WAIT_POLICY defaults to PASSIVE here, set before torch is imported; rerun with
OMP_WAIT_POLICY=ACTIVE to see the difference when the cores are shared.
"""

from __future__ import annotations

import argparse

import salsa_core  # noqa: F401  before numpy and torch: it sets OMP_WAIT_POLICY=PASSIVE before OpenMP loads
import json
import time
from pathlib import Path

import numpy as np
import torch

from salsa_core.config.train import TrainConfig
from salsa_core.descriptor.model import SalsaModelConfig, build_model, count_parameters
from salsa_core.geometry import make_transform
from salsa_core.train.batches import build_triplet_batch
from salsa_core.train.datasets import ArraySequence, TrainingSet
from salsa_core.train.feature_cache import cache_local_features, cached_triplet_loss
from salsa_core.train.mining import Triplet
from salsa_core.train.trainer import batch_losses

KITTI = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "kitti00" / "velodyne"


def triplet_set() -> tuple[TrainingSet, str]:
    names = ("000094.bin", "000095.bin", "000198.bin")
    if all((KITTI / n).is_file() for n in names):
        clouds = [np.fromfile(KITTI / n, np.float32).reshape(-1, 4)[:, :3] for n in names]
        source = "KITTI 00 scans 94/95/198"
    else:
        rng = np.random.default_rng(0)
        clouds = [rng.uniform(-60, 60, (120_000, 3)).astype(np.float32) for _ in names]
        source = "random 120k-point clouds"
    poses = np.stack([np.eye(4), make_transform(translation=[1.0, 0.0, 0.0]), make_transform(translation=[300.0, 0.0, 0.0])])
    return TrainingSet([ArraySequence("bench", "bench", clouds, poses, np.arange(3.0))]), source


def median_ms(times: list[float]) -> float:
    return 1e3 * float(np.median(times))


def synchronized(device: torch.device) -> float:
    """``time.perf_counter()`` once the device's queued work is done (CUDA runs asynchronously)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter()


def bench(model_overrides: dict, max_voxels: int | None, crop_m: float | None, repeats: int, training_set: TrainingSet, device: torch.device) -> None:
    config = TrainConfig.model_validate(
        {"model": model_overrides, "preprocess": {"max_voxels": max_voxels, "crop_radius_m": crop_m}, "augment": {"enabled": True}}
    )
    model = build_model(SalsaModelConfig.from_dict(model_overrides), seed=0).to(device)
    model.train()
    rng = np.random.default_rng(0)
    prepare, forward_backward, voxels = [], [], []
    for _ in range(repeats + 1):
        start = time.perf_counter()
        batch = build_triplet_batch(training_set, [Triplet(0, 1, 2)], config.preprocess, config.augment, config.loss.correspondence_radius_m, rng, device)
        prepared = synchronized(device)
        loss, _ = batch_losses(model, batch, config, torch.Generator().manual_seed(0))
        loss.backward()
        done = synchronized(device)
        model.zero_grad(set_to_none=True)
        prepare.append(prepared - start)
        forward_backward.append(done - prepared)
        voxels.append(len(batch.voxels.points) / 3)
    prepare, forward_backward = prepare[1:], forward_backward[1:]  # the first step warms caches up
    parameters = count_parameters(model).total
    print(
        f"model {json.dumps(model_overrides) or 'default'} ({parameters / 1e6:.2f} M params), max_voxels {max_voxels}, crop {crop_m} m: "
        f"{np.mean(voxels):.0f} voxels/cloud; per cloud: load+augment+voxelize {median_ms(prepare) / 3:.0f} ms, "
        f"forward+losses+backward {median_ms(forward_backward) / 3:.0f} ms"
    )
    bench_frozen(model, config, repeats, training_set, median_ms(forward_backward) / 3, device)


def bench_frozen(model: torch.nn.Module, config: TrainConfig, repeats: int, training_set: TrainingSet, full_step_ms: float, device: torch.device) -> None:
    """The same triplet with the backbone frozen: caching its views once, then aggregator steps."""
    frozen = config.model_copy(update={"frozen_backbone": config.frozen_backbone.model_copy(update={"enabled": True, "views": 2})})
    start = synchronized(device)
    cache = cache_local_features(model, training_set, frozen, device)
    caching_ms = 1e3 * (synchronized(device) - start) / (len(training_set) * cache.num_views)
    rng = np.random.default_rng(0)
    steps = []
    for _ in range(repeats + 1):
        start = synchronized(device)
        cached_triplet_loss(model.aggregator, cache, [Triplet(0, 1, 2)], frozen, rng, device=device).backward()
        steps.append(synchronized(device) - start)
        model.zero_grad(set_to_none=True)
    step_ms = median_ms(steps[1:]) / 3
    print(
        f"  frozen backbone: caching {caching_ms:.0f} ms per cloud and view (once), aggregator forward+loss+backward "
        f"{step_ms:.1f} ms per cloud ({full_step_ms / step_ms:.0f}x less than the full step)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--max-voxels", type=int, nargs="+", default=[4000, 8000, 0])
    parser.add_argument("--crop", type=float, default=50.0, help="crop radius (m); 0 = none")
    parser.add_argument("--model", type=str, default="{}", help="SalsaModelConfig overrides as JSON")
    parser.add_argument("--device", type=str, default="cpu", help="torch device (cpu, cuda)")
    args = parser.parse_args()
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: CUDA is not available to this torch build")
    torch.set_num_threads(args.threads)
    training_set, source = triplet_set()
    on = torch.cuda.get_device_name(device) if device.type == "cuda" else f"{args.threads} torch threads"
    print(f"{source}, {on}, median of {args.repeats} steps (one triplet = 3 clouds each)")
    for cap in args.max_voxels:
        bench(json.loads(args.model), cap or None, args.crop or None, args.repeats, training_set, device)
    caps = " ".join(str(cap) for cap in args.max_voxels)
    print(
        f"rerun: .venv/bin/python bench/bench_train.py --threads {args.threads} --repeats {args.repeats} --max-voxels {caps} "
        f"--crop {args.crop} --model '{args.model}' --device {args.device}"
    )


if __name__ == "__main__":
    main()
