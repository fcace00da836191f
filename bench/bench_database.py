"""Benchmark: Scan Context extraction / comparison and DescriptorDatabase query, save and load.

Rerun: .venv/bin/python bench/bench_database.py [--sizes 1000 10000] [--repeats 50]
Prints medians (ms) over the repeats; nothing is asserted.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from salsa_core.config.database import DatabaseConfig
from salsa_core.database import DescriptorDatabase
from salsa_core.descriptor.salsa_descriptor import SalsaDescriptor
from salsa_core.descriptor.scan_context import ScanContextDescriptor, ScanContextExtractor

KITTI_SCAN = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "kitti00" / "velodyne" / "000094.bin"


def median_ms(function, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return 1e3 * float(np.median(times))


def salsa_descriptor(rng: np.random.Generator, num_points: int) -> SalsaDescriptor:
    vector = rng.normal(size=256).astype(np.float32)
    return SalsaDescriptor(
        global_descriptor=vector / np.linalg.norm(vector),
        keypoints=rng.normal(size=(num_points, 3)).astype(np.float32),
        local_features=rng.normal(size=(num_points, 16)).astype(np.float32),
    )


def scan_context_descriptor(rng: np.random.Generator) -> ScanContextDescriptor:
    return ScanContextDescriptor.from_matrix(rng.uniform(0, 10, (20, 60)) * (rng.random((20, 60)) < 0.6))


def bench_extractor(repeats: int) -> None:
    if KITTI_SCAN.is_file():
        points, source = np.fromfile(KITTI_SCAN, np.float32).reshape(-1, 4)[:, :3], "KITTI 00 scan 94"
    else:
        points, source = np.random.default_rng(0).uniform(-60, 60, (120_000, 3)).astype(np.float32), "synthetic"
    extractor = ScanContextExtractor()
    a = extractor.compute(points)
    b = extractor.compute(points[::-1] @ np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], np.float32).T)
    print(f"scan context compute, {len(points)} points ({source}): {median_ms(lambda: extractor.compute(points), repeats):.2f} ms")
    print(f"scan context compare (20x60, search_ratio 0.1): {1e3 * median_ms(lambda: a.compare(b), repeats * 10):.1f} us")


def bench_database(name: str, make, size: int, repeats: int) -> None:
    rng = np.random.default_rng(1)
    config = DatabaseConfig(top_k=5, preselect=20, exclude_recent_s=30.0)
    database = DescriptorDatabase(config)
    descriptors = [make(rng) for _ in range(size)]
    start = time.perf_counter()
    for i, descriptor in enumerate(descriptors):
        database.add(i, float(i), descriptor)
    add_us = 1e6 * (time.perf_counter() - start) / size
    query = make(rng)
    query_ms = median_ms(lambda: database.query(size, float(size), query), repeats)
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "db.bin"
        save_ms = median_ms(lambda: database.save(path), 3)
        load_ms = median_ms(lambda: DescriptorDatabase.load(path), 3)
        file_mb = path.stat().st_size / 1e6
    print(
        f"{name:>16} n={size:>6}: add {add_us:.1f} us/entry, query {query_ms:.3f} ms (top 5 of 20), "
        f"save {save_ms:.0f} ms, load {load_ms:.0f} ms, file {file_mb:.1f} MB, "
        f"{database.bytes_per_keyframe() / 1e3:.1f} kB/keyframe"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000])
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--salsa-points", type=int, default=128, help="local features per SALSA entry (memory grows with it)")
    args = parser.parse_args()
    bench_extractor(args.repeats)
    for size in args.sizes:
        bench_database("scan_context", scan_context_descriptor, size, args.repeats)
        bench_database(f"salsa({args.salsa_points} pts)", lambda rng: salsa_descriptor(rng, args.salsa_points), size, args.repeats)
    print(f"rerun: .venv/bin/python bench/bench_database.py --sizes {' '.join(map(str, args.sizes))} --salsa-points {args.salsa_points}")


if __name__ == "__main__":
    main()
