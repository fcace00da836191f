"""Does KISS-ICP odometry share the CPU with a Python worker thread? (It holds the GIL.)

Registers simulated 64-beam scans (HDL-64E-like, 1024 columns, the demo city) with KissOdometry
alone, then again while another thread runs pure-Python work (as the keyframe worker's Python
parts do). kiss-icp's bindings keep the GIL during registration, so the two serialise even on
two free cores: the ratio printed is what the node's scan callback pays for a busy worker thread.

Run:  .venv/bin/python bench/bench_odometry_gil.py [--scans 60]
"""

from __future__ import annotations

import argparse
import os
import statistics
import threading
import time

from salsa_core.config.odometry import OdometryConfig
from salsa_core.odometry import KissOdometry
from salsa_core.sim import simulate_sequence, simulation_preset
from salsa_core.sim.config import SENSOR_PRESETS

COMMAND = ".venv/bin/python bench/bench_odometry_gil.py"


def _register_ms(clouds) -> float:
    """Median ms per scan of KissOdometry.register over ``clouds`` (first 5 scans skipped)."""
    odometry = KissOdometry(OdometryConfig())
    times = []
    for cloud in clouds:
        start = time.perf_counter()
        odometry.register(cloud.points, cloud.times)
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times[5:])


def _python_work(stop: threading.Event) -> None:
    total = 0
    while not stop.is_set():
        for i in range(10_000):
            total += i


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scans", type=int, default=60)
    args = parser.parse_args(argv)
    config = simulation_preset("demo", {"sensor": dict(SENSOR_PRESETS["hdl64"]), "max_scans": args.scans})
    clouds = list(simulate_sequence(config).clouds())

    alone = _register_ms(clouds)
    stop = threading.Event()
    worker = threading.Thread(target=_python_work, args=(stop,))
    worker.start()
    try:
        shared = _register_ms(clouds)
    finally:
        stop.set()
        worker.join()
    print(f"KISS-ICP register, {len(clouds)} scans of 64x1024: median {alone:.1f} ms alone, "
          f"{shared:.1f} ms beside a pure-Python thread ({shared / alone:.1f}x)")
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(f"rerun: {COMMAND} --scans {args.scans}")


if __name__ == "__main__":
    main()
