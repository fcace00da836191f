"""What the `salsa` commands do, one function each; printing happens here and in main.py only."""

from __future__ import annotations

import logging
from pathlib import Path

import typer

from salsa_core.config import PipelineConfig, load_config

logger = logging.getLogger(__name__)


def _pipeline_config(config_path: Path | None, descriptor: str | None, stamp_reference: str | None = None) -> PipelineConfig:
    """The file's config (or the defaults) with the command-line overrides; offline replays run the
    keyframe stages on the worker thread like the node does, but never drop a keyframe."""
    overrides: dict = {"threaded": True, "queue_full": "wait"}
    if descriptor:
        overrides["descriptor"] = descriptor
    if stamp_reference:
        overrides["stamp_reference"] = stamp_reference
    return load_config(config_path, overrides)


def run_replay(
    bag: Path,
    out: Path,
    topic: str,
    reference: Path | None,
    config_path: Path | None,
    descriptor: str | None,
    stamp_reference: str | None = None,
) -> dict:
    """Replay ``bag`` through a fresh pipeline and write every output into ``out``."""
    from salsa_core.eval.replay_metrics import evaluate_replay
    from salsa_core.io.rosbag import count_messages, read_pointclouds
    from salsa_core.io.trajectory import read_tum
    from salsa_core.pipeline import LoopClosurePipeline
    from salsa_core.replay import replay
    from salsa_core.report import write_report

    config = _pipeline_config(config_path, descriptor, stamp_reference)
    reference_poses = read_tum(reference) if reference is not None else None
    clouds = read_pointclouds(bag, topic)
    total = count_messages(bag, topic)
    with LoopClosurePipeline(config) as pipeline:
        run = replay(pipeline, clouds, total=total)
    evaluation = evaluate_replay(run, reference_poses).as_dict() if reference_poses is not None else None
    reference_xyz = None
    if reference_poses is not None:
        reference_xyz = _aligned_reference_xyz(run, reference_poses)
    return write_report(run, out, config, evaluation, reference_xyz)


def _aligned_reference_xyz(run, reference_poses):
    """Reference positions (K, 3) expressed in the odometry frame of the run's first scan, for the
    plot (the reference's world frame differs from the odometry frame by the first pose)."""
    import numpy as np

    from salsa_core.eval.trajectory import associate
    from salsa_core.geometry import invert_transform

    stamps = np.array([p.stamp for p in reference_poses])
    poses = np.array([p.T_parent_child for p in reference_poses])
    pairs = associate(stamps, run.stamps[:1], 0.05)
    if pairs.reference_indices.size == 0:
        return None
    T_odom_world = run.T_odom_sensor[0] @ invert_transform(poses[pairs.reference_indices[0]])
    return (T_odom_world[:3, :3] @ poses[:, :3, 3].T).T + T_odom_world[:3, 3]


def print_summary(summary: dict, out: Path) -> None:
    """A short human summary of a replay; the full figures are in summary.json."""
    typer.echo("")
    typer.secho("salsa_ros replay summary", bold=True)
    typer.echo(f"  scans {summary['scans']} (skipped {summary['scans_skipped']}), keyframes {summary['keyframes']}, descriptor {summary['descriptor']}")
    typer.echo(f"  loops accepted {summary['loops_accepted']}, candidates rejected {summary['loops_rejected']}")
    evaluation = summary.get("evaluation")
    if evaluation:
        typer.echo(
            f"  loops true {evaluation['loops_true']}, false {evaluation['loops_false']} "
            f"(precision {evaluation['loop_precision']:.2f}), revisits closed {evaluation['revisits_closed']}/{evaluation['revisits']}"
        )
        typer.echo(f"  ATE odometry {evaluation['ate_odometry_m']:.3f} m -> corrected {evaluation['ate_corrected_m']:.3f} m")
    rt = summary.get("realtime_factor")
    typer.echo(f"  {summary['ms_per_scan']:.1f} ms per scan" + (f", {rt:.2f}x real time" if rt else ""))
    typer.echo(f"  results in {out}/ (summary.json, trajectory.png, loops.csv, result_bag/)")


def run_simulate(out: Path, preset: str, seed: int | None, storage: str):
    """Simulate the preset and write its bag, ground truth and revisits into ``out``."""
    from salsa_core.sim import simulate_sequence, simulation_preset, write_sequence

    overrides = {"world_seed": seed, "route_seed": seed} if seed is not None else None
    sequence = simulate_sequence(simulation_preset(preset, overrides))
    outputs = write_sequence(sequence, out, storage=storage, overwrite=True)
    typer.echo(f"simulated {len(sequence.stamps)} scans: bag {outputs.bag}, ground truth {outputs.ground_truth_tum}")
    return outputs


def run_demo(out: Path, descriptor: str | None, seed: int | None) -> dict:
    """Simulate the demo drive into out/sim, replay it with evaluation into out/replay (the
    simulator stamps each cloud at its sweep's first firing)."""
    outputs = run_simulate(out / "sim", "demo", seed, "mcap")
    return run_replay(outputs.bag, out / "replay", "/points", outputs.ground_truth_tum, None, descriptor, "sweep_start")
