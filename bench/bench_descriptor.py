"""SALSA descriptor latency and memory on the CPU: real KITTI scans and simulated 64-beam scans.

Prints, per torch thread count, the median wall milliseconds per scan of preprocessing
(zero/ground removal + voxelization), backbone (sparse U-Net + SphereFormer), aggregator
(pooling, mixer, PCA) and their sum, plus the CPU time the process spent (less sensitive to other
processes on shared cores); the process's peak resident memory; and training forward+backward
per cloud. Each dataset is timed on the whole cloud and, when trained weights ship, on the input
those weights were trained with (their crop radius and voxel cap, from the checkpoint). Weights
are random here (the cost does not depend on their values). On shared cores, two
torch threads can be many times slower than one: compare with the load average printed.

OMP_WAIT_POLICY defaults to PASSIVE here (set before torch is imported): with OpenMP's default
spinning, two threads on two cores shared with other processes wait for each other at every
parallel region. Rerun with OMP_WAIT_POLICY=ACTIVE to see the difference.

Run:  .venv/bin/python bench/bench_descriptor.py [--threads 2 1] [--repeats 5]
"""

from __future__ import annotations

import argparse
import itertools
import os

import salsa_core  # noqa: F401  before numpy and torch: it sets OMP_WAIT_POLICY=PASSIVE before OpenMP loads
import resource
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from salsa_core.config.salsa import SalsaConfig
from salsa_core.descriptor.extractor import SHIPPED_WEIGHTS, DescriptorExtractor, SalsaPreprocessing
from salsa_core.descriptor.model import VoxelBatch, build_model
from salsa_core.descriptor.preprocess import voxelize
from salsa_core.descriptor.sparse_tensor import SparseLevel
from salsa_core.sim.config import NoiseConfig, simulation_preset, sensor_preset
from salsa_core.sim.scanner import render_scan
from salsa_core.sim.sensors import make_sensor
from salsa_core.sim.trajectory import Trajectory
from salsa_core.sim.world import build_city

KITTI = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "kitti00" / "velodyne"


def kitti_scans() -> list[np.ndarray]:
    """The four KITTI 00 excerpts (x, y, z; ~122k points each), or none when absent."""
    if not KITTI.is_dir():
        print(f"(KITTI excerpts not found at {KITTI}; skipped)")
        return []
    return [np.fromfile(path, dtype=np.float32).reshape(-1, 4)[:, :3] for path in sorted(KITTI.glob("*.bin"))]


def simulated_scans(count: int = 3) -> list[np.ndarray]:
    """64-beam (HDL-64E pattern, 2048 columns) scans from street positions of a simulated city."""
    world = build_city(simulation_preset("demo").city, seed=0)
    sensor = make_sensor(sensor_preset("hdl64_2048"))
    scans = []
    for index in range(count):
        x = float(world.roads.road_x[1] + 15.0 * index)
        y = float(world.roads.road_y[1] + 2.0)
        pose = np.eye(4)
        pose[:3, 3] = [x, y, 1.73 + float(world.scene.ground.height(np.array([x]), np.array([y]))[0])]
        trajectory = Trajectory(times=np.array([0.0, 1.0]), poses=np.stack([pose, pose]))
        cloud = render_scan(world.scene, sensor, trajectory, 0.0, NoiseConfig(), np.random.default_rng(index), 0.0, "velodyne")
        scans.append(cloud.points.astype(np.float32))
    return scans


def _ms(start: float) -> float:
    return (time.perf_counter() - start) * 1e3


def time_inference(model, scans: list[np.ndarray], preprocessing: SalsaPreprocessing, repeats: int) -> dict[str, float]:
    """Median ms per scan of each stage (first pass per scan discarded as warm-up)."""
    stages: dict[str, list[float]] = {"preprocess": [], "backbone": [], "aggregator": [], "total": [], "cpu": []}
    voxels = []
    with torch.inference_mode():
        for points in scans:
            for repeat in range(repeats + 1):
                cpu_start = time.process_time()
                start = time.perf_counter()
                cloud = voxelize(
                    points, model.config.voxel_size_m, preprocessing.ground_height_m, preprocessing.max_voxels, crop_radius_m=preprocessing.crop_radius_m
                )
                t_pre = _ms(start)
                start = time.perf_counter()
                batch = VoxelBatch.from_clouds([cloud])
                local = model.backbone(batch.points, SparseLevel(batch.coords, batch.batch, batch.points, 1))
                t_backbone = _ms(start)
                start = time.perf_counter()
                model.pca(model.aggregator(local, list(batch.cloud_sizes)))
                t_aggregator = _ms(start)
                t_cpu = (time.process_time() - cpu_start) * 1e3
                if repeat:
                    for name, value in zip(stages, (t_pre, t_backbone, t_aggregator, t_pre + t_backbone + t_aggregator, t_cpu)):
                        stages[name].append(value)
            voxels.append(len(cloud))
    result = {name: statistics.median(values) for name, values in stages.items()}
    result["voxels"] = statistics.median(voxels)
    return result


def time_training(scans: list[np.ndarray], config: SalsaConfig, repeats: int, clouds_per_batch: int = 3) -> float:
    """Median ms of forward + backward per cloud, batches of ``clouds_per_batch`` clouds, train mode."""
    model = build_model(seed=0).train()
    clouds = [voxelize(points, config.voxel_size_m, config.ground_height_m) for points in scans[:clouds_per_batch]]
    batch = VoxelBatch.from_clouds(clouds)
    times = []
    for repeat in range(repeats + 1):
        model.zero_grad(set_to_none=True)
        start = time.perf_counter()
        output = model(batch)
        loss = output.raw_global.sum() + output.local_features.square().mean()
        loss.backward()
        if repeat:
            times.append(_ms(start) / len(clouds))
    return statistics.median(times)


def time_keyframe_descriptor(scans: list[np.ndarray], num_turned_views: int, repeats: int) -> float:
    """Median ms of ``DescriptorExtractor.compute`` per scan (the pipeline's keyframe descriptor,
    shipped weights, with ``num_turned_views`` query views); first pass per scan discarded."""
    extractor = DescriptorExtractor(SalsaConfig(num_turned_views=num_turned_views, num_threads=None))
    times = []
    for points in scans:
        for repeat in range(repeats + 1):
            start = time.perf_counter()
            extractor.compute(points)
            if repeat:
                times.append(_ms(start))
    return statistics.median(times)


def descriptor_spread(scans: list[np.ndarray], checkpoint: str | None = None) -> tuple[float, float, float]:
    """Median squared L2 distance between the scans' raw (unit-norm, before PCA) and whitened
    global descriptors (shipped weights, or ``checkpoint``): the triplet loss (margin 0.1) sees
    the raw ones unless the run set ``loss.global_space``. Third: the median share of a cloud's
    voxels each attention-pooling query spreads its weight over (exp of the softmax entropy / N)."""
    extractor = DescriptorExtractor(SalsaConfig(checkpoint=checkpoint, num_turned_views=0))
    output = extractor.describe([extractor.preprocess(points) for points in scans])
    spreads = []
    for descriptors in (output.raw_global, output.global_descriptor):
        values = descriptors.float().numpy()
        squared = ((values[:, None] - values[None]) ** 2).sum(-1)
        spreads.append(float(np.median(squared[np.triu_indices(len(values), 1)])))
    pooling = extractor.model.aggregator.pooling
    shares = []
    with torch.no_grad():
        for cloud in torch.split(output.local_features.float(), list(output.cloud_sizes)):
            weights = pooling.weights(cloud)
            entropy = -(weights * weights.clamp_min(1e-30).log()).sum(dim=1)
            shares.append(float(entropy.exp().median()) / len(cloud))
    return spreads[0], spreads[1], float(np.median(shares))


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[2, 1], help="torch intra-op thread counts to time")
    parser.add_argument("--repeats", type=int, default=5, help="timed passes per scan (after one warm-up)")
    parser.add_argument("--spread-checkpoint", default=None, help="also print the descriptor spread of this checkpoint")
    args = parser.parse_args(argv)
    config = SalsaConfig()
    datasets = {"kitti00 (real, HDL-64E)": kitti_scans(), "simulated HDL-64E city": simulated_scans()}
    model = build_model(seed=0).eval()
    variants = {"whole cloud": SalsaPreprocessing(config.ground_height_m, None, None)}
    shipped = DescriptorExtractor().preprocessing if SHIPPED_WEIGHTS.is_file() else None
    if shipped is not None and (shipped.crop_radius_m, shipped.max_voxels) != (None, None):
        variants[f"shipped weights' input (crop {shipped.crop_radius_m} m, at most {shipped.max_voxels} voxels)"] = shipped
    baseline = peak_rss_mb()
    print(
        f"cpu: {os.cpu_count()} logical cores, load average {os.getloadavg()[0]:.2f} (other processes share the cores), "
        f"OMP_WAIT_POLICY={os.environ['OMP_WAIT_POLICY']}, torch {torch.__version__}"
    )
    for threads in args.threads:
        torch.set_num_threads(threads)
        for (name, scans), (variant, preprocessing) in itertools.product(datasets.items(), variants.items()):
            if not scans:
                continue
            result = time_inference(model, scans, preprocessing, args.repeats)
            points = statistics.median(len(s) for s in scans)
            print(
                f"[{threads} thread{'s' if threads > 1 else ''}] {name}, {variant}: {len(scans)} scans, {points:.0f} points, {result['voxels']:.0f} voxels | "
                f"median ms/scan: preprocess {result['preprocess']:.1f}, backbone {result['backbone']:.1f}, "
                f"aggregator {result['aggregator']:.1f}, total {result['total']:.1f} (CPU time of all threads {result['cpu']:.1f})"
            )
    print(f"peak resident memory: {peak_rss_mb():.0f} MB (after loading the model: {baseline:.0f} MB)")
    real_or_simulated = datasets["kitti00 (real, HDL-64E)"] or datasets["simulated HDL-64E city"]
    if shipped is not None:
        for threads in args.threads:
            torch.set_num_threads(threads)
            timings = {views: time_keyframe_descriptor(real_or_simulated, views, args.repeats) for views in (0, 1)}
            print(
                f"[{threads} thread{'s' if threads > 1 else ''}] keyframe descriptor (DescriptorExtractor.compute, shipped weights): "
                f"as seen only {timings[0]:.1f} ms, with the 180 deg query view (the default) {timings[1]:.1f} ms ({timings[1] / timings[0]:.2f}x)"
            )
        for checkpoint in (None, args.spread_checkpoint) if args.spread_checkpoint else (None,):
            raw, whitened, share = descriptor_spread(real_or_simulated, checkpoint)
            print(
                f"{checkpoint or 'shipped weights'}, {len(real_or_simulated)} scans: median squared distance between global descriptors "
                f"{raw:.5f} before the whitening (what the plain triplet loss, margin 0.1, sees), {whitened:.3f} after it; "
                f"each pooling query weighs {100 * share:.0f}% of a cloud's voxels (median)"
            )
    for threads in args.threads:
        torch.set_num_threads(threads)
        ms = time_training(real_or_simulated, config, max(2, args.repeats // 2))
        print(f"[{threads} thread{'s' if threads > 1 else ''}] training forward+backward: {ms:.0f} ms per cloud (batch of 3 clouds)")
    print(f"peak resident memory with training: {peak_rss_mb():.0f} MB")
    print(f"load average at the end: {os.getloadavg()[0]:.2f}")
    print("rerun: .venv/bin/python bench/bench_descriptor.py " + " ".join(sys.argv[1:]))


if __name__ == "__main__":
    main()
