"""Simulator benchmark: one 64 x 1024 HDL-64-like sweep of a moving sensor in the default
procedural city (4 x 4 drivable blocks of 60-100 m plus a scenery ring), median over scans spread
along a route; also the cost of building the city and planning the route, and a 128 x 1024
Ouster-like sweep and a 10k-point rosette frame for comparison; then a stretch of the demo
drive rendered by one process and by one worker process per core (salsa_core.sim.render_pool,
what `salsa simulate`, `salsa demo`, `salsa evaluate --sim-preset` and training use).

Run:  .venv/bin/python bench/bench_sim.py [--scans 15] [--world-seed 0] [--drive-scans 1800]

Wall time is what a caller waits; process CPU time is the better guide when other processes share
the two cores (both are printed, with the load average).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections.abc import Callable

import numpy as np

from salsa_core.sim.config import NoiseConfig, SimulationConfig, sensor_preset, simulation_preset
from salsa_core.sim.export import simulate_sequence
from salsa_core.sim.render_pool import MIN_SCANS_PER_WORKER, render_scans
from salsa_core.sim.scanner import render_scan
from salsa_core.sim.sensors import make_sensor
from salsa_core.sim.trajectory import plan_city_route
from salsa_core.sim.world import build_city
from salsa_core.workers import available_cpus

COMMAND = ".venv/bin/python bench/bench_sim.py"


def _timed(call: Callable[[], object]) -> tuple[float, float, object]:
    wall, cpu = time.perf_counter(), time.process_time()
    result = call()
    return time.perf_counter() - wall, time.process_time() - cpu, result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=15, help="sweeps timed per sensor")
    parser.add_argument("--world-seed", type=int, default=0)
    parser.add_argument("--drive-scans", type=int, default=1800, help="demo-drive sweeps rendered by one process and by the worker pool (0 = skip)")
    args = parser.parse_args()

    config = SimulationConfig(world_seed=args.world_seed)
    wall, cpu, world = _timed(lambda: build_city(config.city, config.world_seed))
    print(f"city build: {wall:.2f} s wall, {cpu:.2f} s CPU ({world.scene.num_primitives} solids)")
    wall, cpu, trajectory = _timed(
        lambda: plan_city_route(world.roads, world.scene.ground, config.route, config.route_seed, 0.0, 0.1, config.revisit_radius_m, config.revisit_min_gap_s)
    )
    print(f"route plan: {wall:.2f} s wall, {cpu:.2f} s CPU ({trajectory.end_s:.0f} s drive)")

    starts = np.linspace(trajectory.start_s + 5.0, trajectory.end_s - 1.0, args.scans)
    noise = NoiseConfig()
    for preset, name in (("hdl64", "hdl64 64x1024"), ("os1_128", "os1_128 128x1024"), ("livox_avia", "livox_avia 10k")):
        sensor = make_sensor(sensor_preset(preset))
        walls, cpus, points = [], [], []
        for index, start in enumerate(starts):
            rng = np.random.default_rng(index)
            wall, cpu, cloud = _timed(lambda: render_scan(world.scene, sensor, trajectory, float(start), noise, rng, float(start), "lidar"))
            walls.append(wall)
            cpus.append(cpu)
            points.append(len(cloud))
        print(
            f"{name:>17} sweep: median {1e3 * statistics.median(walls):6.1f} ms wall, {1e3 * statistics.median(cpus):6.1f} ms CPU "
            f"(min {1e3 * min(walls):.1f}, max {1e3 * max(walls):.1f} ms wall), {int(statistics.median(points))} points, n={len(walls)}"
        )
    if args.drive_scans > 0:
        _drive(args.drive_scans)
    print(f"load average (1/5/15 min): {' '.join(f'{v:.2f}' for v in os.getloadavg())} on {os.cpu_count()} cores")
    print(f"rerun: {COMMAND} --scans {args.scans} --world-seed {args.world_seed} --drive-scans {args.drive_scans}")


def _drive(scans: int) -> None:
    """The first ``scans`` sweeps of the demo drive (16 x 1024), rendered by one process and by the pool."""
    sequence = simulate_sequence(simulation_preset("demo"))
    indices = range(min(scans, len(sequence)))
    workers = available_cpus()
    one, _, _ = _timed(lambda: sum(1 for _ in render_scans(sequence, indices, workers=1)))
    pooled, _, _ = _timed(lambda: sum(1 for _ in render_scans(sequence, indices, workers=workers)))
    print(
        f"demo drive, {len(indices)} sweeps: {one:.1f} s wall in one process, {pooled:.1f} s with {workers} worker processes "
        f"(workers start only with at least {MIN_SCANS_PER_WORKER} sweeps each): {one / pooled:.2f}x"
    )


if __name__ == "__main__":
    main()
