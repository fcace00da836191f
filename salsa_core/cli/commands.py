"""What the `salsa` commands do, one function each; printing happens here and in main.py only."""

from __future__ import annotations

import logging
import shlex
from collections.abc import Sequence
from contextlib import nullcontext
from pathlib import Path
from typing import TYPE_CHECKING, Any

import typer

from salsa_core.config import PipelineConfig, load_config

if TYPE_CHECKING:
    from salsa_core.eval.odometry_noise import OdometryNoise
    from salsa_core.stopping import StopRequest

logger = logging.getLogger(__name__)

ROS_INSTALL_HINT = "install ros-jazzy-rclpy and ros-jazzy-sensor-msgs (apt) and source /opt/ros/jazzy/setup.bash"
DESCRIPTOR_BATCH = 8
"""Scans per SALSA forward pass in ``salsa evaluate``."""
STOPPED_EXIT_CODE = 75
"""Exit code of a ``salsa train`` that stopped early with a resumable checkpoint (EX_TEMPFAIL:
run it again with --resume)."""
MIN_SIGMA = 1e-6
"""Smallest odometry sigma ``salsa odometry-noise`` suggests (rad or m): an axis without any error
(planar odometry's z) stays valid for the config, which needs sigmas > 0."""


class CommandError(ValueError):
    """A command's inputs do not fit together (the message says what to change)."""


def parse_overrides(items: Sequence[str] | None) -> dict[str, Any]:
    """``KEY=VALUE`` strings (dotted keys, YAML values) -> a nested override dict.

    Example: ``["sensor.rate_hz=1", "max_scans=20"]`` -> ``{"sensor": {"rate_hz": 1}, "max_scans": 20}``.
    """
    import yaml

    overrides: dict[str, Any] = {}
    for item in items or ():
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise CommandError(f"override {item!r} is not KEY=VALUE (e.g. sensor.rate_hz=1)")
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError as error:
            raise CommandError(f"override {item!r}: the value is not valid YAML: {error}") from None
        node = overrides
        *parents, leaf = key.strip().split(".")
        for part in parents:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise CommandError(f"override {item!r} conflicts with an earlier override of {part!r}")
            node = child
        node[leaf] = value
    return overrides


def _pipeline_config(config_path: Path | None, descriptor: str | None, stamp_reference: str | None = None) -> PipelineConfig:
    """The file's config (or the defaults) with the command-line overrides; offline replays run the
    keyframe stages in a worker process, as the node does, but never drop a keyframe."""
    overrides: dict = {"worker": "process", "queue_full": "wait"}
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
    stop: StopRequest | None = None,
    *,
    map_session: Path | None = None,
    map_reference: Path | None = None,
    save_session: Path | None = None,
    initial_pose: str | None = None,
) -> dict | None:
    """Replay ``bag`` through a fresh pipeline, or one that loaded ``map_session`` (a saved session
    the bag's scans relocalise against), and write every output into ``out``; ``save_session``
    then receives the session with every keyframe, the loaded ones included. ``initial_pose``
    ("x,y,z,yaw_deg": m, m, m, deg) is where the first scan lies in the map's frame, for --map.

    With ``stop`` (its signals caught while the replay runs) the replay may end early; its outputs
    then cover the scans before the stop. Returns the summary, or None when it stopped before the
    first scan (nothing is written then).
    """
    from salsa_core.eval.replay_metrics import evaluate_replay
    from salsa_core.io.rosbag import count_messages, read_pointclouds
    from salsa_core.io.trajectory import read_tum
    from salsa_core.pipeline import LoopClosurePipeline
    from salsa_core.replay import replay
    from salsa_core.report import write_report

    _refuse_a_file_as_out(out, "the replay's outputs")
    if map_reference is not None and (map_session is None or reference is None):
        raise CommandError("--map-reference scores the loops to a loaded map: give it with --map and --reference")
    if initial_pose is not None and map_session is None:
        raise CommandError("--initial-pose places the drive in a loaded map's frame: give it with --map")
    T_map_first = _initial_pose(initial_pose) if initial_pose is not None else None
    if map_session is not None and not map_session.is_file():
        raise CommandError(f"--map {map_session}: no such file; give a session written by salsa replay --save-session or the node's ~/save_session")
    config = _pipeline_config(config_path, descriptor, stamp_reference)
    reference_poses = read_tum(reference) if reference is not None else None
    map_reference_poses = read_tum(map_reference) if map_reference is not None else None
    clouds = read_pointclouds(bag, topic)
    total = count_messages(bag, topic)
    pipeline = LoopClosurePipeline(config) if map_session is None else LoopClosurePipeline.load(map_session, config)
    with pipeline, stop.signals_caught() if stop is not None else nullcontext():
        if T_map_first is not None:
            pipeline.set_initial_pose(T_map_first)
        run = replay(pipeline, clouds, total=total, stop=stop)
        if save_session is not None and len(run.stamps):
            pipeline.save(save_session)
    if run.stopped is not None and len(run.stamps) == 0:
        typer.echo(f"replay stopped ({run.stopped}) before its first scan; nothing written to {out}")
        return None
    evaluation, reference_xyz, failure = None, None, None
    if reference_poses is not None:
        try:
            evaluation = evaluate_replay(run, reference_poses, map_reference=map_reference_poses).as_dict()
        except ValueError as error:  # e.g. a reference of another drive: keep the replay's outputs all the same
            failure = error
        else:
            reference_xyz = _aligned_reference_xyz(run, reference_poses)
    summary = write_report(run, out, config, evaluation, reference_xyz, map_session=map_session, saved_session=save_session)
    if failure is not None:
        raise CommandError(f"--reference {reference}: {failure}. The replay's outputs are in {out}/, without the evaluation")
    return summary


def _initial_pose(text: str):
    """(4, 4) T_map_sensor from --initial-pose "x,y,z,yaw_deg" (salsa_core.geometry.planar_pose)."""
    from salsa_core.geometry import planar_pose

    try:
        return planar_pose(text)
    except ValueError as error:
        raise CommandError(f"--initial-pose {error}") from None


def _aligned_reference_xyz(run, reference_poses):
    """Reference positions (K, 3) for the plot, placed at the run's first scan: in its odometry frame,
    or, once the drive has closed loops to a loaded map, in the map frame through the first scan's
    corrected pose (the reference's world frame differs from either by the first pose)."""
    from salsa_core.eval.trajectory import associate
    from salsa_core.geometry import invert_transform
    from salsa_core.io.trajectory import pose_arrays

    reference = pose_arrays(reference_poses)
    pairs = associate(reference.stamps, run.stamps[:1], 0.05)
    if pairs.reference_indices.size == 0:
        return None
    T_first = run.corrected_trajectory()[0] if run.loops_to_map else run.T_odom_sensor[0]
    T_frame_world = T_first @ invert_transform(reference.poses[pairs.reference_indices[0]])
    return (T_frame_world[:3, :3] @ reference.poses[:, :3, 3].T).T + T_frame_world[:3, 3]


def print_summary(summary: dict, out: Path) -> None:
    """A short human summary of a replay; the full figures are in summary.json."""
    typer.echo("")
    typer.secho("salsa_ros replay summary", bold=True)
    typer.echo(f"  scans {summary['scans']} (skipped {summary['scans_skipped']}), keyframes {summary['keyframes']}, descriptor {summary['descriptor']}")
    typer.echo(f"  loops accepted {summary['loops_accepted']}, candidates rejected {summary['loops_rejected']}")
    if summary.get("map_session"):
        typer.echo(f"  map {summary['map_session']}: {summary['map_keyframes']} keyframes loaded, loops to it {summary['loops_to_map']}")
    evaluation = summary.get("evaluation")
    if evaluation:
        typer.echo(
            f"  loops true {evaluation['loops_true']}, false {evaluation['loops_false']} "
            f"(precision {evaluation['loop_precision']:.2f}), revisits closed {evaluation['revisits_closed']}/{evaluation['revisits']}"
        )
        typer.echo(
            f"  loop pose error median {evaluation['loop_pose_error_median_m']:.3f} m / {evaluation['loop_pose_error_median_deg']:.2f} deg, "
            f"max {evaluation['loop_pose_error_max_m']:.3f} m / {evaluation['loop_pose_error_max_deg']:.2f} deg, wrong {evaluation['loops_wrong_pose']}"
        )
        typer.echo(f"  ATE odometry {evaluation['ate_odometry_m']:.3f} m -> corrected {evaluation['ate_corrected_m']:.3f} m")
        typer.echo(
            f"  revisit offset (RMS, same place on two passes) odometry {evaluation['revisit_error_odometry_m']:.3f} m "
            f"-> corrected {evaluation['revisit_error_corrected_m']:.3f} m"
        )
        if evaluation.get("map_offset_corrected_m") is not None:
            typer.echo(f"  offset from the loaded map where the drive passes through it (RMS): {evaluation['map_offset_corrected_m']:.3f} m")
    rt = summary.get("realtime_factor")
    typer.echo(f"  {summary['ms_per_scan']:.1f} ms per scan" + (f", {rt:.2f}x real time" if rt else ""))
    typer.echo(f"  results in {out}/ (summary.json, trajectory.png, loops.csv, map.pcd, result_bag/)")
    if summary.get("saved_session"):
        typer.echo(f"  session of every keyframe saved to {summary['saved_session']}")
    if summary.get("stopped"):
        typer.secho(f"  stopped early ({summary['stopped']}): these cover the first {summary['scans']} scans only", bold=True)


def run_odometry_noise(
    odometries: Sequence[Path], references: Sequence[Path], spacing_m: float, drift_length_m: float, max_time_diff_s: float
) -> OdometryNoise:
    """Measure the odometry error of each odometry TUM file against its reference TUM file, pooled."""
    from salsa_core.eval.odometry_noise import Drive, measure_odometry_noise
    from salsa_core.io.trajectory import pose_arrays, read_tum

    if not odometries or len(odometries) != len(references):
        raise CommandError(
            f"give one --reference per odometry file, in order (got {len(odometries)} odometry, {len(references)} --reference)"
        )
    drives = []
    for odometry, reference in zip(odometries, references):
        estimate, truth = pose_arrays(read_tum(odometry)), pose_arrays(read_tum(reference))
        drives.append(Drive(truth.stamps, truth.poses, estimate.stamps, estimate.poses, name=str(odometry)))
    return measure_odometry_noise(drives, spacing_m, drift_length_m, max_time_diff_s)


def print_odometry_noise(noise: OdometryNoise) -> None:
    """Per axis: the error over one keyframe step, over the drift length, and the random-walk sigma."""
    from salsa_core.config.pose_graph import ODOM_SIGMA_FIELDS

    step, drift = noise.step, noise.drift
    typer.echo(
        f"odometry error per axis of the sensor frame: {step.num_stretches} steps of {step.length_m:g} m, "
        f"{drift.num_stretches} stretches of {drift.length_m:g} m of reference path"
    )
    typer.echo(f"  {'pose_graph field':<22}{'step RMS':>10}{'step median':>13}{f'{drift.length_m:g} m RMS':>11}{'random walk':>13}")
    for name, step_rms, step_median, drift_rms, walk in zip(ODOM_SIGMA_FIELDS, step.rms, step.median_abs, drift.rms, noise.random_walk_sigmas):
        typer.echo(f"  {name:<22}{step_rms:>10.4g}{step_median:>13.4g}{drift_rms:>11.4g}{walk:>13.4g}")
    typer.echo(
        f"  (rad, m; random walk = the per-step sigma whose chain of {drift.length_m / step.length_m:g} steps spreads the "
        f"{drift.length_m:g} m RMS: above the step RMS where the drift is systematic, below it where the error is jitter)"
    )
    typer.echo("pose_graph:  # per axis the larger of the step RMS and the random walk (how the defaults were chosen)")
    for name, sigma in zip(ODOM_SIGMA_FIELDS, noise.suggested_sigmas):
        typer.echo(f"  {name}: {max(sigma, MIN_SIGMA):.2g}")


def simulation_config(preset: str, seed: int | None, overrides: dict[str, Any] | None = None, sensor: str | None = None):
    """The preset's SimulationConfig with ``seed`` (world, route and noise), the sensor preset
    ``sensor`` and ``overrides`` applied."""
    from salsa_core.sim import SENSOR_PRESETS, SIMULATION_PRESETS
    from salsa_core.train.sim_data import simulation_for

    if preset not in SIMULATION_PRESETS:
        raise CommandError(f"unknown simulation preset {preset!r}; choose one of {', '.join(sorted(SIMULATION_PRESETS))}")
    if sensor is not None and sensor not in SENSOR_PRESETS:
        raise CommandError(f"unknown sensor preset {sensor!r}; choose one of {', '.join(sorted(SENSOR_PRESETS))}")
    return simulation_for(preset, seed, sensor, overrides)


def run_simulate(
    out: Path, preset: str, seed: int | None, storage: str, overrides: dict[str, Any] | None = None, sensor: str | None = None, workers: int = 1
):
    """Simulate the preset (with the sensor preset ``sensor``) and write its bag, ground truth and
    revisits into ``out``, the scans rendered by ``workers`` processes (0 = one per CPU core)."""
    from salsa_core.sim import simulate_sequence, write_sequence

    sequence = simulate_sequence(simulation_config(preset, seed, overrides, sensor))
    outputs = write_sequence(sequence, out, storage=storage, overwrite=True, workers=workers)
    typer.echo(f"simulated {len(sequence.stamps)} scans: bag {outputs.bag}, ground truth {outputs.ground_truth_tum}")
    return outputs


def demo_replay_folder(out: Path) -> Path:
    """Where ``salsa demo --out OUT`` writes the replay's results."""
    return out / "replay"


def run_demo(out: Path, descriptor: str | None, seed: int | None, workers: int = 1) -> dict:
    """Simulate the demo drive into out/sim (rendered by ``workers`` processes), replay it with
    evaluation into ``demo_replay_folder(out)`` (the simulator stamps each cloud at its sweep's first firing)."""
    _pipeline_config(None, descriptor, "sweep_start")  # a bad --descriptor fails now, not after the drive is rendered
    outputs = run_simulate(out / "sim", "demo", seed, "mcap", workers=workers)
    return run_replay(outputs.bag, demo_replay_folder(out), "/points", outputs.ground_truth_tum, None, descriptor, "sweep_start")


# --- play --------------------------------------------------------------------------------------


def run_play(argv: Sequence[str]) -> int:
    """``salsa play``: hand the arguments to salsa_ros.bag_player (its parser owns the options).

    The bag and topic are checked before ROS starts, so a wrong path fails at once.

    Raises:
        CommandError: rclpy (or another ROS package) is not importable.
    """
    try:
        from salsa_ros import bag_player
    except ImportError as error:
        missing = getattr(error, "name", None) or str(error)
        raise CommandError(f"salsa play needs ROS 2 for Python, but {missing} is not importable: {ROS_INSTALL_HINT}") from None
    settings = bag_player.settings_from_args(list(argv))
    bag_player.cloud_topic(settings.bag, settings.topic)
    return bag_player.main(list(argv))


# --- train / fit-pca ---------------------------------------------------------------------------


def training_config(config_path: Path, bags: Sequence[Path] = (), references: Sequence[Path] = (), topic: str = "/points"):
    """The TrainConfig of ``config_path`` with each ``--bag`` appended to its ``data:`` recipe.

    A bag without a reference becomes a ``bag_weak`` source (its own KISS-ICP odometry labels
    it); with ``references`` (one per bag, in order) each becomes a ``bag`` source.
    """
    from salsa_core.config.train import TrainConfig

    config = load_config(config_path, model=TrainConfig)
    if not bags:
        if references:
            raise CommandError("--reference needs a --bag to go with it")
        return config
    if references and len(references) != len(bags):
        raise CommandError(f"{len(bags)} --bag but {len(references)} --reference; give one reference per bag, in order, or none (weak labels)")
    for path in [*bags, *references]:
        if not Path(path).exists():
            raise FileNotFoundError(f"{path} not found")
    sources = [dict(source) for source in config.model_dump(mode="json")["data"]]
    stems = [Path(bag).stem for bag in bags]
    for index, bag in enumerate(bags):
        source: dict[str, Any] = {"kind": "bag_weak", "path": str(bag), "topic": topic}
        if references:
            source.update(kind="bag", reference=str(references[index]))
        if stems.count(Path(bag).stem) > 1:  # e.g. two `salsa simulate` folders, each with bag/
            source["name"] = f"{Path(bag).resolve().parent.name}_{Path(bag).stem}"
        sources.append(source)
    return config.model_validate({**config.model_dump(mode="json"), "data": sources})


def _command_line(*parts: object) -> str:
    return shlex.join(str(p) for p in parts if p is not None)


def run_train(
    config_path: Path,
    out: Path,
    resume: bool,
    bags: Sequence[Path],
    references: Sequence[Path],
    topic: str,
    init_weights: Path | None = None,
    stop: StopRequest | None = None,
    device: str | None = None,
):
    """Train SALSA on the recipe of ``config_path`` (+ ``bags``) into ``out``, from random weights
    or from ``init_weights`` (fine-tuning), until the end or until ``stop`` asks.

    Returns:
        The run's TrainResult; None when ``resume`` found the run already trained to its end.
    """
    from salsa_core.train.checkpoint import periodic_checkpoints
    from salsa_core.train.sources import run_training
    from salsa_core.train.trainer import FINAL_CHECKPOINT

    config = training_config(config_path, bags, references, topic)
    if init_weights is not None:
        if not Path(init_weights).is_file():
            raise FileNotFoundError(f"--init-weights {init_weights} not found")
        config = config.model_copy(update={"init_weights": str(init_weights)})
    if device is not None:
        config = config.model_validate({**config.model_dump(mode="json"), "device": device})
    checkpoints = Path(out) / "checkpoints"
    if not resume and (periodic_checkpoints(checkpoints) or (checkpoints / FINAL_CHECKPOINT).is_file()):
        raise CommandError(f"{out} already holds a training run; pass --resume to continue it, or choose another --out")
    if resume and _finished(checkpoints / FINAL_CHECKPOINT, config):
        typer.echo(f"{out} has trained its whole schedule already; nothing to resume: {checkpoints / FINAL_CHECKPOINT}")
        return None
    argv = ["salsa", "train", "--config", config_path, "--out", out]
    argv += ["--resume"] if resume else []
    for index, bag in enumerate(bags):
        argv += ["--bag", bag] + (["--reference", references[index]] if references else [])
    argv += ["--topic", topic] if bags else []
    argv += ["--init-weights", init_weights] if init_weights is not None else []
    argv += ["--device", device] if device is not None else []
    result = run_training(config, out, resume=resume, command=_command_line(*argv), stop=stop)
    if result.stopped is not None:
        again = argv if resume else [*argv[:6], "--resume", *argv[6:]]
        again += ["--time-limit", f"{stop.time_limit_s:g}"] if stop is not None and stop.time_limit_s is not None else []
        typer.echo(f"stopped ({result.stopped}) after {result.trained_steps} trained of {result.steps} steps")
        typer.echo(f"  checkpoint {result.checkpoint}\n  log {result.log_csv}\n  curves {result.curves_png}")
        typer.echo(f"  continue: {_command_line(*again)}")
        return result
    loss = f"{result.final_loss:.4f}" if result.final_loss is not None else "n/a (no step trained)"
    typer.echo(f"trained {result.trained_steps}/{result.steps} steps, last-epoch mean loss {loss}")
    typer.echo(f"  checkpoint {result.checkpoint}\n  log {result.log_csv}\n  curves {result.curves_png}")
    typer.echo(f"  next: salsa fit-pca {result.checkpoint} --config {config_path} --out {Path(out) / 'salsa_pca.pt'}")
    return result


def _finished(final: Path, config) -> bool:
    """Whether ``final`` ends a run of ``config`` (the same effective TrainConfig, every step taken)."""
    from salsa_core.config.train import training_recipe
    from salsa_core.train.checkpoint import load_train_state
    from salsa_core.train.sources import effective_config

    if not final.is_file():
        return False
    state = load_train_state(final)
    same = training_recipe(state.train_config) == training_recipe(effective_config(config).model_dump(mode="json"))
    return same and state.progress.step >= state.metadata["total_steps"]


def _own_training_config(checkpoint: Path):
    """The training config ``checkpoint`` records: a training state's own, or the last stage's of a model checkpoint."""
    from salsa_core.config.train import TrainConfig
    from salsa_core.descriptor.checkpoint import load_checkpoint
    from salsa_core.train.checkpoint import is_train_state, load_train_state

    if is_train_state(checkpoint):
        return TrainConfig.model_validate(load_train_state(checkpoint).train_config)
    recorded = load_checkpoint(checkpoint).metadata.extra.get("train_config")
    if not recorded:
        raise CommandError(f"{checkpoint} records no training data recipe; give --config with the data to fit the PCA on")
    return TrainConfig.model_validate(recorded)


def run_fit_pca(
    checkpoint: Path,
    config_path: Path | None,
    out: Path,
    bags: Sequence[Path],
    references: Sequence[Path],
    topic: str,
    max_frames: int | None,
    batch_size: int,
    device: str | None,
    workers: int = 1,
):
    """Fit the PCA whitening of a training state or model checkpoint on training data (described by
    up to ``workers`` processes on the CPU, 0 = one per core); write ``out``."""
    from salsa_core.train.pca import fit_pca
    from salsa_core.train.sources import build_training_set

    if not Path(checkpoint).is_file():
        raise FileNotFoundError(f"checkpoint {checkpoint} not found")
    if config_path is not None:
        config = training_config(config_path, bags, references, topic)
    else:
        if bags:
            raise CommandError("--bag needs --config (the bags are added to that config's data recipe)")
        config = _own_training_config(checkpoint)
        logger.info("data recipe from the checkpoint's own training config")
    argv = ["salsa", "fit-pca", checkpoint, "--out", out] + (["--config", config_path] if config_path else [])
    argv += [part for bag in bags for part in ("--bag", bag)] + [part for ref in references for part in ("--reference", ref)]
    argv += ["--max-frames", max_frames] if max_frames else []
    fit = fit_pca(
        checkpoint, build_training_set(config), out, max_frames=max_frames, batch_size=batch_size, device=device or config.device,
        command=_command_line(*argv), whitening=config.whitening, workers=workers,
    )
    pairs = f" and {fit.num_pairs} pairs of one place" if fit.method == "learned" else ""
    typer.echo(f"{fit.method} whitening {fit.in_dim} -> {fit.out_dim} fitted on {fit.num_descriptors} descriptors{pairs}; wrote {fit.checkpoint}")
    return fit


def run_export_weights(train_state: Path, out: Path, evaluations: Sequence[Path]):
    """Write the float16 model checkpoint of a PCA-fitted training state (the shipped weights' format),
    or rewrite a model checkpoint with the figures of ``evaluations``."""
    from salsa_core.descriptor.checkpoint import load_checkpoint
    from salsa_core.train.export import export_weights

    if not Path(train_state).is_file():
        raise FileNotFoundError(f"{train_state} not found; give a training state (salsa fit-pca output) or a model checkpoint")
    argv = ["salsa", "export-weights", train_state, "--out", out] + [part for path in evaluations for part in ("--evaluation", path)]
    written = export_weights(train_state, out, evaluations, command=_command_line(*argv))
    loaded = load_checkpoint(written)
    size_mb = Path(written).stat().st_size / 1e6
    typer.echo(f"wrote {written} ({size_mb:.1f} MB, {len(loaded.metadata.evaluation)} evaluation figures)")
    typer.echo(f"  trained on {loaded.metadata.trained_on}")
    return written


# --- evaluate ----------------------------------------------------------------------------------


def _is_kitti_folder(path: Path) -> bool:
    return path.is_dir() and (path / "velodyne").is_dir()


def evaluation_sequence(
    source: Path | None,
    reference: Path | None,
    topic: str,
    sim_preset: str | None,
    seed: int | None,
    sim_overrides: dict[str, Any] | None,
    sensor: str | None = None,
    step: int = 1,
    accumulate: int = 1,
    workers: int = 1,
):
    """The sequence with poses to evaluate on: a bag + TUM reference, a KITTI-format folder, or
    a simulated drive (every ``step``-th sweep rendered into memory by ``workers`` processes, 0 =
    one per CPU core); with ``accumulate`` > 1 each scan merged with the ``accumulate - 1`` before
    it through the reference poses."""
    from salsa_core.train.datasets import MergedScanSequence

    if accumulate < 1:
        raise CommandError(f"--accumulate must be >= 1 scan, got {accumulate}")
    if accumulate == 1:
        return _single_scan_sequence(source, reference, topic, sim_preset, seed, sim_overrides, sensor, step, workers)
    # A simulated drive renders every sweep and the merge keeps every step-th; other sources refuse --step themselves.
    base = _single_scan_sequence(source, reference, topic, sim_preset, seed, sim_overrides, sensor, 1 if sim_preset is not None else step, workers)
    return MergedScanSequence(base, accumulate, step)


def _single_scan_sequence(source, reference, topic, sim_preset, seed, sim_overrides, sensor, step, workers):
    """:func:`evaluation_sequence`'s input, one scan per frame."""
    from salsa_core.train.bag_data import reference_bag_sequence
    from salsa_core.train.datasets import KittiScanSequence, PcdFolderSequence

    if (source is None) == (sim_preset is None):
        raise CommandError("give exactly one input: a bag (with --reference), a KITTI-format folder, or --sim-preset NAME")
    if sim_preset is not None:
        if reference is not None:
            raise CommandError("--reference is for bags; a simulated drive has its own ground truth")
        from salsa_core.sim.render_pool import RenderPool
        from salsa_core.train.sim_data import simulated_sequence

        name = f"sim_{sim_preset}" + (f"_{sensor}" if sensor else "") + (f"_seed{seed}" if seed is not None else "")
        with RenderPool(workers) as pool:
            return simulated_sequence(simulation_config(sim_preset, seed, sim_overrides, sensor), name, name, step, pool=pool)
    if seed is not None or sim_overrides or sensor is not None or step != 1:
        raise CommandError("--seed, --sensor, --step and --set apply to --sim-preset only")
    source = Path(source)
    if not source.exists():
        raise FileNotFoundError(f"{source} not found; give a ROS 2 bag (folder, .mcap or .db3) or a KITTI-format folder")
    if _is_kitti_folder(source):
        if reference is not None:
            raise CommandError(f"{source} is a KITTI-format folder with its own poses.txt; drop --reference")
        return KittiScanSequence(source)
    if PcdFolderSequence.is_folder(source):
        if reference is not None:
            raise CommandError(f"{source} is a keyframe folder with its own optimized_poses.txt; drop --reference")
        return PcdFolderSequence(source)
    if reference is None:
        raise CommandError(f"evaluating the bag {source} needs --reference ref.tum (T_world_sensor of the clouds' frame over the bag's time)")
    return reference_bag_sequence(source, reference, topic)


def _descriptors(sequence, extractor, salsa: bool, keep_local: bool, workers: int = 1) -> list:
    """Per scan: a PlaceDescriptor; for SALSA without ``keep_local`` only its global descriptors
    (local features of a whole sequence take a lot of memory; only re-ranking needs them), computed
    by up to ``workers`` processes (0 = one per CPU core)."""
    from tqdm import tqdm

    from salsa_core.eval.progress import progress_interval

    count = len(sequence)
    with tqdm(total=count, desc="salsa" if salsa else "scan context", unit="scan", leave=False, mininterval=progress_interval()) as bar:
        described = []
        if not salsa:
            for index in range(count):
                described.append(extractor.compute(sequence.load(index)))
                bar.update(1)
            return described
        from salsa_core.descriptor.describe_pool import describe_batches

        batches = ([sequence.load(i) for i in range(start, min(count, start + DESCRIPTOR_BATCH))] for start in range(0, count, DESCRIPTOR_BATCH))
        for batch in describe_batches(extractor, batches, count, workers, keep_local):
            described += batch
            bar.update(len(batch))
        return described


def salsa_weights_note(extractor) -> str:
    """Where the evaluated SALSA weights come from (random weights said loudly)."""
    if extractor.weights_path is None:
        return (
            "salsa: RANDOM weights (salsa.checkpoint is unset and no trained weights ship with the package); "
            "its figures only show the untrained baseline. Pass --checkpoint or salsa.checkpoint in --config."
        )
    return f"salsa: weights {extractor.weights_path} (trained on {extractor.metadata.trained_on}; PCA fitted: {extractor.metadata.pca_fitted})"


def _evaluation_config(config_path: Path | None, checkpoint: Path | None) -> PipelineConfig:
    overrides: dict[str, Any] = {"salsa": {"checkpoint": str(checkpoint)}} if checkpoint is not None else {}
    return load_config(config_path, overrides)


def check_evaluation_inputs(config_path: Path | None, checkpoint: Path | None, descriptors: Sequence[str], out: Path | None) -> None:
    """Refuse what would make :func:`run_evaluate` fail only after the scans are rendered or loaded and
    described: a bad ``--config``, a SALSA checkpoint that is not there, an ``--out`` that is a file."""
    config = _evaluation_config(config_path, checkpoint)
    if "salsa" in descriptors and config.salsa.checkpoint is not None and not Path(config.salsa.checkpoint).is_file():
        raise FileNotFoundError(f"SALSA checkpoint {config.salsa.checkpoint} not found; set salsa.checkpoint (or --checkpoint) to an existing file")
    if out is not None:
        _refuse_a_file_as_out(out, "retrieval.json and the other results")


def _refuse_a_file_as_out(out: Path, contents: str) -> None:
    """CommandError when ``out`` is an existing file: the command writes ``contents`` into a folder there."""
    if Path(out).exists() and not Path(out).is_dir():
        raise CommandError(f"--out {out} is a file; give a folder for {contents}")


def run_evaluate(
    sequence,
    descriptors: Sequence[str],
    config_path: Path | None,
    checkpoint: Path | None,
    rerank: bool,
    map_duration_s: float,
    exclusion_s: float,
    out: Path | None,
    verify: bool = False,
    workers: int = 1,
    *,
    rerank_top: int,
) -> dict:
    """Recall@1/5 at 5 and 20 m, MRR and F1max of each descriptor on ``sequence`` (SALSA's
    descriptors and SpectralGV's scores computed by up to ``workers`` processes, 0 = one per CPU
    core); prints the table and, when ``out`` is given, writes ``out/retrieval.json``,
    ``out/retrieval.csv``, ``out/queries.csv`` (one row per query and descriptor),
    ``out/recall_curve.png`` and ``out/precision_recall.png``. With ``verify`` also the loops the
    pipeline's verifier accepts per query scan (salsa_core.eval.verified_loops): a second table,
    ``verified`` in retrieval.json and ``out/verified.csv``. With ``rerank``, SpectralGV re-orders
    each query's ``rerank_top`` nearest entries (the row ``salsa+sgv``, or ``salsa+sgv@K`` when
    ``rerank_top`` is not the protocol's ``PROTOCOL_TOP``)."""
    from salsa_core.eval.retrieval import PROTOCOL_TOP, split_by_time
    from salsa_core.eval.verified_loops import VERIFIED_QUERY_FIELDS, format_verified_table, verify_map_queries
    from salsa_core.factories import make_extractor, make_verifier
    from salsa_core.train.evaluate import SpectralGVReranking, evaluate_descriptors, format_table

    base = _evaluation_config(config_path, checkpoint)
    evaluations, verified, notes, depths = [], [], [], []
    options = {"map_duration_s": map_duration_s, "exclusion_s": exclusion_s}
    for name in descriptors:
        config = base.model_copy(update={"descriptor": name})
        extractor = make_extractor(config)
        per_scan = _descriptors(sequence, extractor, salsa=name == "salsa", keep_local=rerank or verify, workers=workers)
        if verify:
            database = config.retrieval_database()
            depths.append(f"{name} {database.top_k}")
            verified.append(verify_map_queries(
                per_scan, sequence, split_by_time(sequence.stamps, map_duration_s), make_verifier(config),
                f"{name} verified", database=database, keyframes=config.keyframes, gates=config.icp_gates,
                pose_graph=config.pose_graph,
            ))
        if name == "salsa":
            notes.append(salsa_weights_note(extractor))
            evaluations.append(evaluate_descriptors(per_scan, sequence, name, **options))
            if rerank:
                with SpectralGVReranking(per_scan, sequence.poses[:, :3, 3], base.spectral_gv, workers=workers) as reranking:
                    evaluations.append(evaluate_descriptors(
                        per_scan, sequence, "salsa+sgv" if rerank_top == PROTOCOL_TOP else f"salsa+sgv@{rerank_top}", top=rerank_top,
                        rerank=reranking.map_query(sequence.stamps, map_duration_s), sequential_rerank=reranking.sequential(), **options,
                    ))
            del per_scan
        else:
            if rerank:
                notes.append(f"{name}: not re-ranked (SpectralGV needs SALSA keypoints and local features)")
            evaluations.append(evaluate_descriptors(per_scan, sequence, name, **options))
    if any(e.retrieval.num_queries == 0 for e in evaluations):
        notes.append(
            f"no query scan (after the first {map_duration_s:g} s) lies within 5 m of a map scan: Recall and MRR are 0 by default; "
            "lower --map-duration so that revisits fall after the map part"
        )
    if rerank:
        ranking_score = "score alone" if base.spectral_gv.overlap_radius_m is None else "score times overlap"
        notes.append(
            f"salsa+sgv: the top {rerank_top} of each query re-ordered by SpectralGV as the verifier ranks them (scores within "
            f"{base.spectral_gv.nearest_score_ratio:g} of the best nearest first; Recall and MRR over those {rerank_top}); "
            f"F1max of the sequential top {rerank_top}'s first-ranked candidate, thresholded on the best SpectralGV ranking score "
            f"({ranking_score}) of that top {rerank_top}"
        )
    table = format_table(evaluations)
    typer.echo(f"{sequence.name}: {len(sequence)} scans, map = first {map_duration_s:g} s, F1max exclusion window {exclusion_s:g} s")
    typer.echo(table)
    typer.echo("(R@k_Xm: Recall@k, a map scan within X m among the top k; MRR at 5 m; F1max of sequential top-1 retrieval; all in %)")
    if verified:
        typer.echo(format_verified_table(verified))
        first = verified[0]
        typer.echo(
            f"(the pipeline's verifier on the candidates its database returns for every query scan ({', '.join(depths)}), the map "
            f"as another session: revisits = query scans with a map scan within {first.revisit_radius_m:g} m, closed = those with an "
            f"accepted loop within {first.tolerance_m:g} m / {first.tolerance_deg:g} deg of the true relative pose, in %; "
            "wrong = accepted loops beyond that; pose error medians of the right ones)"
        )
    for note in notes:
        typer.echo(f"note: {note}")
    results = {
        "sequence": sequence.name,
        "scans": len(sequence),
        "map_duration_s": map_duration_s,
        "exclusion_s": exclusion_s,
        "rows": [e.row() for e in evaluations],
        "notes": notes,
    }
    if verified:
        results["verified"] = [v.row() for v in verified]
    if out is not None:
        _write_results(Path(out), results, evaluations, sequence, map_duration_s)
        if verified:
            _write_csv(Path(out) / "verified.csv", [row for v in verified for row in v.query_rows()], list(VERIFIED_QUERY_FIELDS))
        typer.echo(f"results in {out}/ (retrieval.json, retrieval.csv, queries.csv{', verified.csv' if verified else ''}, recall_curve.png, precision_recall.png)")
    return results


def _write_results(out: Path, results: dict, evaluations: Sequence, sequence, map_duration_s: float) -> None:
    import json

    from salsa_core.eval.retrieval import split_by_time
    from salsa_core.eval.retrieval_report import QUERY_FIELDS, plot_precision_recall, plot_recall_curves, query_rows

    out.mkdir(parents=True, exist_ok=True)
    (out / "retrieval.json").write_text(json.dumps(results, indent=2) + "\n")
    rows = results["rows"]
    _write_csv(out / "retrieval.csv", rows, list(rows[0]) if rows else ["sequence", "descriptor"])
    split = split_by_time(sequence.stamps, map_duration_s)
    queries = [row for e in evaluations for row in query_rows(e.descriptor, e.retrieval, split, sequence.stamps)]
    _write_csv(out / "queries.csv", queries, list(QUERY_FIELDS))
    title = f"{sequence.name}: {evaluations[0].retrieval.num_queries if evaluations else 0} queries"
    plot_recall_curves([(e.descriptor, e.retrieval.recall_curve(5.0)) for e in evaluations], title, out / "recall_curve.png")
    plot_precision_recall([(e.descriptor, e.f1) for e in evaluations], f"{sequence.name}: sequential loop detection", out / "precision_recall.png")


def _write_csv(path: Path, rows: list[dict], fields: list[str]) -> None:
    import csv

    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
