"""Verification benchmark: latency of SpectralGV / RANSAC / ICP, and metric localisation.

Latency (synthetic keyframes: a box scene seen from two poses, SALSA-like keypoints with 50%
true features): SpectralGV over the top-k candidates (as configured, and ranked by the score alone
without the overlap weighting), mutual-NN matching + RANSAC, and ICP per
candidate, with the point counts used.

Metric localisation (simulated revisits, salsa_core.sim ``demo`` city and route): revisit pairs
(a later scan and its closest earlier scan within 5 m, at least 30 s apart) rendered from the
ground-truth poses (static sweeps: as if perfectly deskewed); keypoints and local features are
either 0.5 m voxels above the ground cut with hand-crafted FPFH (``--features fpfh``, the default)
or the SALSA network's keypoints and 16-d features (``--features salsa``, shipped weights). Success
within 2 m and 5 deg, mean RTE (m) and RRE (deg) over successes, as in the SALSA paper's 6-DoF
evaluation, for the RANSAC pose (the paper's protocol) and after ICP; plus how many pairs the
SALSA verifier's default gates accept.

Run:  .venv/bin/python bench/bench_verification.py [--repeats 15] [--pairs 60] [--threads 1] [--skip-localisation] [--features salsa]

Targets (2 CPU cores): SpectralGV over the top 20 <= 50 ms, RANSAC <= 30 ms and ICP <= 30 ms per
candidate. The load average is printed: other processes on the same cores inflate wall time.

OMP_WAIT_POLICY defaults to PASSIVE here (set before torch is imported): with torch's default
spinning OpenMP workers, torch on 2 threads and numpy's BLAS both slow down by up to 10x when the
two cores are shared (measured). Rerun with OMP_WAIT_POLICY=ACTIVE to see the difference.
"""

from __future__ import annotations

import os

import salsa_core  # noqa: F401  before numpy and torch: it sets OMP_WAIT_POLICY=PASSIVE before OpenMP loads

import argparse
import statistics
import sys
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np
import torch

from salsa_core.cli.commands import salsa_weights_note
from salsa_core.config.salsa import SalsaConfig
from salsa_core.config.verification import IcpConfig, IcpGatesConfig, RansacConfig, SpectralGVConfig
from salsa_core.descriptor.extractor import DescriptorExtractor
from salsa_core.descriptor.salsa_descriptor import SalsaDescriptor
from salsa_core.eval.localization import evaluate_localization
from salsa_core.geometry import invert_transform, make_transform, transform_points, voxel_downsample, yaw_matrix
from salsa_core.sim.config import simulation_preset
from salsa_core.sim.export import simulate_sequence
from salsa_core.sim.scanner import render_scan
from salsa_core.sim.trajectory import Trajectory
from salsa_core.types import DescriptorMatch, Keyframe, LoopCandidate
from salsa_core.verification.fpfh import fpfh_features
from salsa_core.verification.icp import prepare_source, prepare_target, refine_match_pose
from salsa_core.verification.salsa_verifier import SalsaVerifier, match_keypoints
from salsa_core.verification.spectral_gv import SpectralGV

COMMAND = ".venv/bin/python bench/bench_verification.py"


@dataclass(frozen=True)
class Timing:
    """Median wall-clock and process CPU time of one call (ms); CPU time counts all threads and
    is the better guide when other processes share the cores."""

    wall_ms: float
    cpu_ms: float

    def __str__(self) -> str:
        return f"{self.wall_ms:.1f} ms (CPU {self.cpu_ms:.1f} ms)"


def _median_ms(function, repeats: int) -> Timing:
    function()  # warm-up
    wall, cpu = [], []
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        function()
        wall.append((time.perf_counter() - start) * 1e3)
        cpu.append((time.process_time() - start_cpu) * 1e3)
    return Timing(statistics.median(wall), statistics.median(cpu))


def _box_world(rng: np.random.Generator) -> np.ndarray:
    """(N, 3) world points on a ground plane and 40 boxes, 60 m around the origin."""
    ground = rng.uniform(-60, 60, size=(60000, 2))
    parts = [np.c_[ground, np.full(len(ground), -1.7)]]
    for _ in range(40):
        centre, size = rng.uniform(-55, 55, size=2), np.r_[rng.uniform(1, 8, size=2), rng.uniform(1, 10)]
        local = rng.uniform(-0.5, 0.5, size=(3000, 3)) * size
        axis = rng.integers(0, 3, size=3000)
        local[np.arange(3000), axis] = np.where(axis == 2, 0.5, rng.choice([-0.5, 0.5], size=3000)) * size[axis]
        local[:, 2] += -1.7 + 0.5 * size[2]
        local[:, :2] += centre
        parts.append(local)
    return np.vstack(parts)


def _scan(world: np.ndarray, T_world_sensor: np.ndarray, rng: np.random.Generator, points: int) -> np.ndarray:
    local = transform_points(invert_transform(T_world_sensor), world)
    local = local[np.linalg.norm(local[:, :2], axis=1) < 50.0] + rng.normal(0, 0.02, size=(1, 3))
    local = voxel_downsample(local[rng.permutation(len(local))], 0.5)
    return local[:points].astype(np.float32)


def _descriptor(keypoints: np.ndarray, features: np.ndarray) -> SalsaDescriptor:
    return SalsaDescriptor(np.zeros(256, np.float32), keypoints.astype(np.float32), features.astype(np.float32))


def latency(repeats: int, top_k: int, keypoints: int, scan_points: int, sgv_config: SpectralGVConfig) -> None:
    load_start = os.getloadavg()[0]
    rng = np.random.default_rng(0)
    world = _box_world(rng)
    T_world_query = make_transform(yaw_matrix(2.0), [4.0, -3.0, 0.0])
    match_scan = _scan(world, np.eye(4), rng, scan_points)
    query_scan = _scan(world, T_world_query, rng, scan_points)
    match_keypoints_ = match_scan[rng.choice(len(match_scan), size=keypoints, replace=False)]
    match_features = rng.normal(size=(keypoints, 16)).astype(np.float32)
    query_keypoints = transform_points(invert_transform(T_world_query), match_keypoints_) + rng.normal(0, 0.03, size=(keypoints, 3))
    match = _descriptor(match_keypoints_, match_features)

    def query_with_outliers(fraction: float) -> SalsaDescriptor:
        features = match_features + 0.05 * rng.normal(size=match_features.shape).astype(np.float32)
        outliers = rng.random(keypoints) < fraction
        features[outliers] = rng.normal(size=(int(outliers.sum()), 16))
        return _descriptor(query_keypoints, features)

    query = query_with_outliers(0.5)
    hard_query = query_with_outliers(0.95)

    sgv = SpectralGV(sgv_config)
    candidates_kp = [match.keypoints] + [rng.permutation(match.keypoints) for _ in range(top_k - 1)]
    candidates_f = [match.local_features] * top_k
    sgv_ms = _median_ms(lambda: sgv.score(query.keypoints, query.local_features, candidates_kp, candidates_f), repeats)
    by_score = SpectralGV(sgv_config.model_copy(update={"overlap_radius_m": None}))
    by_score_ms = _median_ms(lambda: by_score.score(query.keypoints, query.local_features, candidates_kp, candidates_f), repeats)

    ransac_config = RansacConfig()
    result = match_keypoints(query, match, ransac_config)
    ransac_ms = _median_ms(lambda: match_keypoints(query, match, ransac_config), repeats)
    hard = match_keypoints(hard_query, match, ransac_config)
    hard_ransac_ms = _median_ms(lambda: match_keypoints(hard_query, match, ransac_config), repeats)

    icp_config, gates = IcpConfig(), IcpGatesConfig()
    fixed = prepare_target(query_scan, icp_config)

    def icp_per_candidate():
        moving = prepare_source(match_scan, icp_config)
        return refine_match_pose(fixed, moving, result.T_target_source, icp_config, gates.inlier_distance_m, icp_config.refine_correspondence_m)

    query_prepare_ms = _median_ms(lambda: prepare_target(query_scan, icp_config), repeats)
    icp_ms = _median_ms(icp_per_candidate, repeats)
    moving = prepare_source(match_scan, icp_config)
    iterations = icp_per_candidate().icp.iterations

    print(f"latency on {torch.get_num_threads()} torch threads, {os.cpu_count()} CPUs, OMP_WAIT_POLICY={os.environ['OMP_WAIT_POLICY']}, "
          f"1-min load average {load_start:.1f} at start, {os.getloadavg()[0]:.1f} at end; medians of {repeats} runs (after one warm-up)")
    n = min(keypoints, sgv_config.num_points)
    print(f"  SpectralGV, top {top_k}: {sgv_ms}  (query {keypoints} keypoints -> N={n} "
          f"correspondences, candidates {keypoints} -> {min(keypoints, sgv_config.candidate_points)} searched; "
          f"batch_size {sgv_config.batch_size}: compatibility memory (batch_size + 1) N^2 4 B = "
          f"{(min(sgv_config.batch_size, top_k) + 1) * n ** 2 * 4 / 2**20:.1f} MiB)")
    print(f"  SpectralGV, top {top_k}, ranked by the score alone (overlap_radius_m null; {sgv_config.overlap_radius_m} m above): {by_score_ms}")
    print(f"  RANSAC per candidate (mutual NN of {min(keypoints, ransac_config.num_points)} query keypoints against {keypoints} and back "
          f"against {keypoints}, then hypotheses): {ransac_ms}  ({result.num_correspondences} correspondences, "
          f"{result.num_inliers} inliers, {result.iterations} hypotheses)")
    print(f"  RANSAC, 95% outlier features: {hard_ransac_ms}  ({hard.num_correspondences} correspondences, "
          f"{hard.num_inliers} inliers, {hard.iterations} hypotheses)")
    print(f"  ICP per candidate: {icp_ms}  ({len(match_scan)} -> {len(moving)} moving points, "
          f"{len(fixed.points)} fixed points, {iterations} iterations, {icp_config.method})")
    print(f"  ICP query preparation (voxel grid, KD-tree + normals of {len(fixed.points)} points, once per query, shared by its "
          f"candidates): {query_prepare_ms}")


def _render(world, sensor, noise, T_world_sensor: np.ndarray, seed: int) -> np.ndarray:
    """(N, 3) float64 points of one static sweep from ``T_world_sensor``, sensor frame."""
    trajectory = Trajectory(np.array([0.0, 1.0]), np.stack([T_world_sensor, T_world_sensor]))
    return render_scan(world.scene, sensor, trajectory, 0.0, noise, np.random.default_rng(seed), 0.0, "lidar").points


def _fpfh_keyframe(index: int, points: np.ndarray, T_world_sensor: np.ndarray, ground_z_m: float, radius_m: float) -> Keyframe:
    voxels = voxel_downsample(points, 0.5)
    keypoints = voxels[voxels[:, 2] > ground_z_m]
    descriptor = _descriptor(keypoints, fpfh_features(keypoints, radius_m=radius_m))
    return Keyframe(index, float(index), T_world_sensor, voxels.astype(np.float32), descriptor)


def _salsa_keyframe(index: int, points: np.ndarray, T_world_sensor: np.ndarray, extractor: DescriptorExtractor) -> Keyframe:
    return Keyframe(index, float(index), T_world_sensor, voxel_downsample(points, 0.5).astype(np.float32), extractor.compute(points))


def localisation(pairs: int, ground_z_m: float, radius_m: float, features: str) -> None:
    sequence = simulate_sequence(simulation_preset("demo"))
    world, sensor, noise, poses, revisits = sequence.world, sequence.sensor, sequence.config.noise, sequence.poses, sequence.revisits
    first = np.concatenate([[True], revisits.query[1:] != revisits.query[:-1]])  # closest match per query
    queries, matches = revisits.query[first], revisits.match[first]
    chosen = np.linspace(0, len(queries) - 1, min(pairs, len(queries))).round().astype(int)
    verifier = SalsaVerifier()
    extractor = DescriptorExtractor() if features == "salsa" else None

    def keyframe(index: int) -> Keyframe:
        points = _render(world, sensor, noise, poses[index], index)
        if extractor is not None:
            return _salsa_keyframe(index, points, poses[index], extractor)
        return _fpfh_keyframe(index, points, poses[index], ground_z_m, radius_m)

    truths, ransac_poses, refined_poses, accepted, times, rejections = [], [], [], 0, [], Counter()
    for k in chosen:
        q, m = int(queries[k]), int(matches[k])
        query, match = keyframe(q), keyframe(m)
        truths.append(invert_transform(poses[m]) @ poses[q])
        ransac = match_keypoints(query.descriptor, match.descriptor, verifier.ransac)
        ransac_poses.append(ransac.T_target_source)
        if ransac.T_target_source is None:
            refined_poses.append(None)
        else:
            fixed, moving = prepare_target(query.points, verifier.icp), prepare_source(match.points, verifier.icp)
            refined = refine_match_pose(fixed, moving, ransac.T_target_source, verifier.icp, verifier.icp_gates.inlier_distance_m,
                                        verifier.icp.refine_correspondence_m)
            refined_poses.append(refined.T_match_query)
        start = time.perf_counter()
        (decision,) = verifier.verify(query, [(match, LoopCandidate(q, m, 0, DescriptorMatch(0.0)))])
        times.append((time.perf_counter() - start) * 1e3)
        accepted += decision.accepted
        if not decision.accepted:
            rejections[decision.failure.gate] += 1
    heading = revisits.heading_diff_deg[first][chosen]
    source = (f"SALSA local features ({salsa_weights_note(extractor)})" if extractor is not None
              else f"FPFH features (radius {radius_m} m), keypoints above z = {ground_z_m} m")
    print(f"metric localisation: {len(chosen)} revisit pairs of the 'demo' route ({len(queries)} revisiting scans; "
          f"{int((heading > 135).sum())} opposite-direction), {source}")
    for name, estimates in (("RANSAC (paper protocol)", ransac_poses), ("RANSAC + ICP", refined_poses)):
        result = evaluate_localization(estimates, truths)
        print(f"  {name}: success {100 * result.success_rate:.1f}% (2 m, 5 deg), mean RTE {result.mean_rte_m:.3f} m, "
              f"mean RRE {result.mean_rre_deg:.3f} deg")
    rejected = ", ".join(f"{gate} {count}" for gate, count in rejections.most_common()) or "none"
    print(f"  accepted by the default SALSA gates: {accepted}/{len(chosen)} (rejected by: {rejected}); verify() median "
          f"{statistics.median(times):.0f} ms per pair (SpectralGV + RANSAC + ICP, one candidate)")
    print("  paper (learned SALSA features, KITTI easy, RANSAC): 99.1% success, RTE 0.13 m, RRE 0.25 deg")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=15, help="timed runs per latency figure")
    parser.add_argument("--top-k", type=int, default=20, help="candidates scored by SpectralGV")
    parser.add_argument("--keypoints", type=int, default=2500, help="SALSA-like keypoints per cloud (default: the shipped weights' voxel cap, one keypoint per voxel)")
    parser.add_argument("--scan-points", type=int, default=20000, help="keyframe points (0.5 m voxels) per cloud")
    parser.add_argument("--pairs", type=int, default=60, help="revisit pairs for metric localisation")
    parser.add_argument("--ground-z", type=float, default=-1.5, help="keypoints below this sensor-frame height are dropped (m)")
    parser.add_argument("--fpfh-radius", type=float, default=2.5, help="FPFH support radius (m)")
    parser.add_argument("--sgv-points", type=int, default=None, help="SpectralGV query points N (default: the config default)")
    parser.add_argument("--sgv-candidate-points", type=int, default=None, help="SpectralGV candidate points searched (default: config)")
    parser.add_argument("--threads", type=int, default=SalsaConfig().num_threads, help="torch intra-op threads (default: salsa.num_threads, the pipeline's)")
    parser.add_argument("--skip-localisation", action="store_true", help="latency only")
    parser.add_argument("--features", choices=("fpfh", "salsa"), default="fpfh", help="local features for localisation: FPFH stand-ins or the SALSA network (shipped weights)")
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    print(f"rerun: {COMMAND} {' '.join(sys.argv[1:])}".rstrip())
    sgv_config = SpectralGVConfig(**{k: v for k, v in (("num_points", args.sgv_points), ("candidate_points", args.sgv_candidate_points)) if v})
    latency(args.repeats, args.top_k, args.keypoints, args.scan_points, sgv_config)
    if not args.skip_localisation:
        localisation(args.pairs, args.ground_z, args.fpfh_radius, args.features)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
