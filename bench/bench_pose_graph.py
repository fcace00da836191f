"""Pose-graph benchmark: iSAM2 step times and ATE on a synthetic multi-lap drive with loops.

Rerun: .venv/bin/python bench/bench_pose_graph.py [--keyframes 2000] [--false-loops 3]
Prints median / p95 times of add_keyframe and of a loop step (add_loop + optimize), the total
time, and the ATE of odometry alone and after loop closure, per robust kernel.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial.transform import Rotation

from salsa_core.config.pose_graph import PoseGraphConfig
from salsa_core.geometry import invert_transform, make_transform, yaw_matrix
from salsa_core.pose_graph import PoseGraph


def drive(num_keyframes: int, lap: int, rng: np.random.Generator) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Ground truth T_map_sensor on laps of a 2 m-spaced circle, and drifting odometry."""
    radius = 2.0 * lap / (2 * np.pi)
    truth = []
    for k in range(num_keyframes):
        angle = 2 * np.pi * k / lap
        truth.append(make_transform(yaw_matrix(angle), [radius * np.sin(angle), radius * (1 - np.cos(angle)), 0.0]))
    odometry = [np.eye(4)]
    for k in range(1, num_keyframes):
        noise = make_transform(Rotation.from_rotvec(rng.normal(0, 0.002, 3) + [0, 0, 0.0002]).as_matrix(), rng.normal(0, 0.02, 3))
        odometry.append(odometry[-1] @ invert_transform(truth[k - 1]) @ truth[k] @ noise)
    return truth, odometry


def run(config: PoseGraphConfig, truth, odometry, loops) -> dict[str, float]:
    by_query: dict[int, list] = {}
    for query, match, T in loops:
        by_query.setdefault(query, []).append((match, T))
    graph = PoseGraph(config)
    keyframe_times, loop_times = [], []
    start = time.perf_counter()
    for k, T in enumerate(odometry):
        t0 = time.perf_counter()
        graph.add_keyframe(k, T)
        keyframe_times.append(time.perf_counter() - t0)
        if k in by_query:
            t0 = time.perf_counter()
            for match, T_match_query in by_query[k]:
                graph.add_loop(k, match, T_match_query)
            graph.optimize()
            loop_times.append(time.perf_counter() - t0)
    total = time.perf_counter() - start
    estimates = graph.estimates()
    ate = float(np.sqrt(np.mean([np.sum((estimates[k][:3, 3] - truth[k][:3, 3]) ** 2) for k in estimates])))
    return {
        "keyframe_ms_median": 1e3 * float(np.median(keyframe_times)),
        "keyframe_ms_p95": 1e3 * float(np.percentile(keyframe_times, 95)),
        "loop_ms_median": 1e3 * float(np.median(loop_times)),
        "loop_ms_p95": 1e3 * float(np.percentile(loop_times, 95)),
        "total_s": total,
        "ate_m": ate,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--keyframes", type=int, default=2000)
    parser.add_argument("--lap", type=int, default=250, help="keyframes per lap")
    parser.add_argument("--true-loops", type=int, default=20)
    parser.add_argument("--false-loops", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    truth, odometry = drive(args.keyframes, args.lap, rng)
    queries = np.linspace(args.lap + 5, args.keyframes - 1, args.true_loops).astype(int)
    loops = [(int(q), int(q - args.lap), invert_transform(truth[q - args.lap]) @ truth[q]) for q in queries]
    for q in rng.choice(np.arange(args.lap, args.keyframes), args.false_loops, replace=False):
        loops.append((int(q), int(q - args.lap // 2), make_transform(translation=[1.0, 0.0, 0.0])))  # far apart in truth
    odom_ate = float(np.sqrt(np.mean([np.sum((o[:3, 3] - t[:3, 3]) ** 2) for o, t in zip(odometry, truth)])))
    print(f"{args.keyframes} keyframes, {args.true_loops} true + {args.false_loops} false loops; odometry ATE {odom_ate:.2f} m")
    for kernel in ("cauchy", "huber", "gaussian"):
        r = run(PoseGraphConfig(robust_kernel=kernel), truth, odometry, loops)
        print(f"{kernel:8s} ATE {r['ate_m']:6.2f} m | add_keyframe median {r['keyframe_ms_median']:.2f} ms "
              f"(p95 {r['keyframe_ms_p95']:.2f}) | loop step median {r['loop_ms_median']:.1f} ms "
              f"(p95 {r['loop_ms_p95']:.1f}) | total {r['total_s']:.1f} s")
    print("rerun: .venv/bin/python bench/bench_pose_graph.py " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items()))


if __name__ == "__main__":
    main()
