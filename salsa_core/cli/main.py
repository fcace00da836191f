"""`salsa`: simulate, replay, demo, evaluate, train, fit-pca, play.

Each command is a thin wrapper: it parses options, configures logging and calls library code
(salsa_core.cli.commands holds the bodies). Unusable inputs exit with code 2 and a message.
"""

from __future__ import annotations

import enum
import logging
from pathlib import Path
from typing import List, Optional

import typer

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="salsa_ros: LiDAR loop closure with SALSA place recognition (ROS-free tools).",
)


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )


def _fail(message: str) -> None:
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code=2)


@app.callback()
def _main(verbose: bool = typer.Option(False, "--verbose", "-v", help="debug logging")) -> None:
    _setup_logging(verbose)


_RENDER_WORKERS_HELP = "processes that render the simulated scans (0 = one per CPU core; 1 = render in this process); the scans are the same whatever the number"
_DESCRIBE_WORKERS_HELP = "processes that describe the frames on the CPU (0 = one per CPU core; 1 = describe in this process); the descriptors are the same whatever the number"


@app.command()
def simulate(
    out: Path = typer.Option(..., "--out", help="output folder (bag, ground_truth.tum, revisits.csv, simulation.yaml)"),
    preset: str = typer.Option("demo", help="scenario preset: demo, corridor, ..."),
    seed: Optional[int] = typer.Option(None, help="world and route seed (default: the preset's)"),
    storage: str = typer.Option("mcap", help="bag storage: mcap or sqlite3"),
    sensor: Optional[str] = typer.Option(None, help="sensor preset (vlp16, hdl32, hdl64, os1_64, os1_128, livox_avia); default the preset's"),
    overrides: Optional[List[str]] = typer.Option(
        None, "--set", metavar="KEY=VALUE", help="override a SimulationConfig field, dotted keys, YAML values (repeatable), e.g. --set max_scans=50 --set sensor.columns=256"
    ),
    workers: int = typer.Option(0, min=0, help=_RENDER_WORKERS_HELP),
) -> None:
    """Simulate a LiDAR drive and write it as a ROS 2 bag with ground truth.

    Run again into the same --out, it replaces the drive it wrote there. A bag there that it did not
    write (no simulation.yaml beside it) is kept: nothing is written and the command exits with code 2.
    """
    from salsa_core.cli.commands import parse_overrides, run_simulate

    _guard(lambda: run_simulate(out, preset, seed, storage, parse_overrides(overrides), sensor, workers))


@app.command()
def replay(
    bag: Path = typer.Argument(..., help="ROS 2 bag folder or file (sqlite3 or MCAP)"),
    out: Path = typer.Option(..., "--out", help="output folder"),
    topic: str = typer.Option("/points", help="PointCloud2 topic"),
    reference: Optional[Path] = typer.Option(None, help="reference trajectory (TUM) for ATE/RPE and loop precision/recall"),
    config: Optional[Path] = typer.Option(None, help="pipeline YAML (see config/pipeline.yaml)"),
    descriptor: Optional[str] = typer.Option(None, help="override the descriptor: scan_context or salsa"),
    stamp_reference: Optional[str] = typer.Option(
        None, help="what the clouds' header stamps mark: sweep_end (default) or sweep_start (salsa simulate, Ouster)"
    ),
    map_session: Optional[Path] = typer.Option(
        None, "--map", help="saved session to relocalise against (--save-session, or the node's ~/save_session); the bag's keyframes form a new session"
    ),
    map_reference: Optional[Path] = typer.Option(
        None, help="reference trajectory (TUM) of the drive that made --map, in --reference's world frame: scores the loops to the map too "
        "(the map's drive must lie earlier in time for its places to count as revisits)"
    ),
    save_session: Optional[Path] = typer.Option(
        None, help="write the session after the replay: every keyframe, the loaded map's too (the node's map_file loads it)"
    ),
    initial_pose: Optional[str] = typer.Option(
        None, help="x,y,z,yaw_deg (m, m, m, deg): where the first scan lies in --map's frame; loops to the map are checked against it "
        "until the first one joins the drive, as the node's /initialpose does"
    ),
) -> None:
    """Run the loop-closure pipeline over a bag as fast as it goes and write every result.

    With --map the bag relocalises against a saved session: loops to it are accepted once a second
    nearby keyframe confirms them, and the drive is then drawn in the map's frame.

    Ctrl-C or SIGTERM ends the replay before the next scan; the outputs are written for the scans
    replayed so far (summary.json says why it stopped) and the exit code is 128 + the signal's number.
    """
    from salsa_core.cli.commands import print_summary, run_replay
    from salsa_core.stopping import REPLAY_STOPS, StopRequest

    stop = StopRequest(on_signal=REPLAY_STOPS)
    summary = _guard(lambda: run_replay(
        bag, out, topic, reference, config, descriptor, stamp_reference, stop,
        map_session=map_session, map_reference=map_reference, save_session=save_session, initial_pose=initial_pose,
    ))
    if summary is not None:
        print_summary(summary, out)
    if stop.signal_number is not None:
        raise typer.Exit(code=128 + stop.signal_number)


@app.command()
def demo(
    out: Path = typer.Option(Path("runs/demo"), "--out", help="output folder"),
    descriptor: Optional[str] = typer.Option(None, help="override the descriptor: scan_context or salsa"),
    seed: Optional[int] = typer.Option(None, help="simulation seed (default: the demo preset's)"),
    workers: int = typer.Option(0, min=0, help=_RENDER_WORKERS_HELP),
) -> None:
    """Simulate the built-in drive with revisits, replay it, evaluate it, print a summary.

    The drive goes to OUT/sim (as salsa simulate --out OUT/sim: a re-run replaces the drive there,
    a bag that is not a simulated drive is kept and refused), the replay's results to OUT/replay.
    """
    from salsa_core.cli.commands import demo_replay_folder, print_summary, run_demo

    summary = _guard(lambda: run_demo(out, descriptor, seed, workers))
    print_summary(summary, demo_replay_folder(out))


class Descriptor(str, enum.Enum):
    scan_context = "scan_context"
    salsa = "salsa"


@app.command()
def evaluate(
    source: Optional[Path] = typer.Argument(None, metavar="BAG|FOLDER", help="ROS 2 bag (with --reference), KITTI-format folder (velodyne/, poses.txt, calib.txt) or keyframe folder (Scans/*.pcd, optimized_poses.txt, times.txt); omit with --sim-preset"),
    reference: Optional[Path] = typer.Option(None, help="TUM trajectory of the bag's cloud frame (bags only)"),
    topic: str = typer.Option("/points", help="PointCloud2 topic (bags)"),
    sim_preset: Optional[str] = typer.Option(None, help="evaluate on a simulated drive instead: demo, corridor"),
    seed: Optional[int] = typer.Option(None, help="world and route seed of --sim-preset"),
    overrides: Optional[List[str]] = typer.Option(None, "--set", metavar="KEY=VALUE", help="SimulationConfig override for --sim-preset (repeatable)"),
    sensor: Optional[str] = typer.Option(None, help="sensor preset of --sim-preset (vlp16, hdl32, hdl64, os1_64, os1_128, livox_avia); default the preset's"),
    step: int = typer.Option(1, min=1, help="--sim-preset: render every step-th sweep"),
    workers: int = typer.Option(
        0, min=0, help="processes that render the --sim-preset scans and compute the SALSA descriptors and the SpectralGV scores of --rerank (0 = one per CPU core; 1 = this process alone); the figures are the same whatever the number"
    ),
    accumulate: int = typer.Option(1, min=1, help="merge each evaluated scan with the N-1 scans before it through the reference poses, as keyframes.accumulate_scans does in the pipeline (scans; 4 for Livox-style sensors)"),
    descriptors: Optional[List[Descriptor]] = typer.Option(None, "--descriptor", help="descriptor to evaluate (repeatable; default both)"),
    config: Optional[Path] = typer.Option(None, help="pipeline YAML: descriptor settings (salsa.checkpoint, scan_context.*, spectral_gv.*)"),
    checkpoint: Optional[Path] = typer.Option(None, help="SALSA checkpoint (overrides salsa.checkpoint); without one SALSA has random weights unless trained ones ship"),
    rerank: bool = typer.Option(False, "--rerank", help="also report SALSA with each query's top 20 (--rerank-top) re-ordered by SpectralGV, for Recall/MRR and for F1max (holds every scan's SALSA keypoints and local features in memory)"),
    rerank_top: Optional[int] = typer.Option(
        None, "--rerank-top", min=5, max=100,
        help="--rerank: the nearest entries of each query that SpectralGV re-orders (default 20, the field's protocol; at least 5 for Recall@5; another number names the row salsa+sgv@K)",
    ),
    verify: bool = typer.Option(False, "--verify", help="also run the pipeline's verifier (config: database.top_k candidates for Scan Context, salsa_gates.rerank_top_k for SALSA, the gates) on every query scan and count the revisits its accepted loops close and the loops with a wrong pose (verified.csv)"),
    map_duration: float = typer.Option(170.0, min=0.0, help="the first seconds form the map, later scans are queries (s)"),
    exclusion: float = typer.Option(30.0, min=0.0, help="F1max: scans newer than this before the query are not searched (s)"),
    out: Optional[Path] = typer.Option(
        None, "--out",
        help="write the results into this folder: retrieval.json, retrieval.csv, queries.csv (one row per query and descriptor), "
        "verified.csv (with --verify), recall_curve.png and precision_recall.png",
    ),
) -> None:
    """Place-recognition figures on a sequence with poses: Recall@1/5 at 5 and 20 m, MRR, F1max."""
    from salsa_core.cli.commands import check_evaluation_inputs, evaluation_sequence, parse_overrides, run_evaluate
    from salsa_core.eval.retrieval import PROTOCOL_TOP

    if rerank_top is not None and not rerank:
        _fail(f"--rerank-top {rerank_top} applies to --rerank only: add --rerank (and a SALSA --descriptor) or drop --rerank-top")
    names = [d.value for d in descriptors] if descriptors else [d.value for d in Descriptor]
    _guard(lambda: check_evaluation_inputs(config, checkpoint, names, out))
    sequence = _guard(lambda: evaluation_sequence(source, reference, topic, sim_preset, seed, parse_overrides(overrides), sensor, step, accumulate, workers))
    _guard(lambda: run_evaluate(sequence, list(dict.fromkeys(names)), config, checkpoint, rerank, map_duration, exclusion, out, verify=verify, workers=workers, rerank_top=PROTOCOL_TOP if rerank_top is None else rerank_top))


_BAG_HELP = "bag added to the config's data recipe (repeatable): weak labels from its own odometry, or with --reference a reference trajectory"


@app.command()
def train(
    config: Path = typer.Option(..., "--config", help="training YAML (TrainConfig: data, model, triplets, loss, augment, optim)"),
    out: Path = typer.Option(..., "--out", help="run folder: checkpoints/, train_log.csv, train_curves.png, train_config.yaml"),
    resume: bool = typer.Option(False, "--resume", help="continue from the newest periodic checkpoint in --out"),
    bags: Optional[List[Path]] = typer.Option(None, "--bag", help=_BAG_HELP),
    references: Optional[List[Path]] = typer.Option(None, "--reference", help="TUM reference of each --bag, in order (kind bag instead of bag_weak)"),
    topic: str = typer.Option("/points", help="PointCloud2 topic of the --bag sources"),
    init_weights: Optional[Path] = typer.Option(
        None, "--init-weights", help="start from these weights (e.g. salsa_core/weights/salsa.pt) to fine-tune on your own data; overrides init_weights in --config"
    ),
    device: Optional[str] = typer.Option(
        None, "--device", help="torch device of this run (cpu, cuda, cuda:1); overrides device in --config; a run may resume on another device"
    ),
    time_limit: Optional[float] = typer.Option(
        None, "--time-limit", min=0.0, help="stop after the step that passes this many seconds since the command started, with a resumable checkpoint (exit code 75)"
    ),
) -> None:
    """Train the SALSA network on the config's data recipe (progress bar, CSV log, checkpoints).

    Ctrl-C or SIGTERM (a cluster's time limit or preemption), like --time-limit, stops the run after
    its current step with a checkpoint that --resume continues exactly; it exits with code 75
    (EX_TEMPFAIL: run it again with --resume). A second Ctrl-C stops at once.
    """
    from salsa_core.cli.commands import STOPPED_EXIT_CODE, run_train
    from salsa_core.stopping import StopRequest

    stop = StopRequest(time_limit)
    result = _guard(lambda: run_train(config, out, resume, bags or [], references or [], topic, init_weights, stop, device))
    if result is not None and result.stopped is not None:
        raise typer.Exit(code=STOPPED_EXIT_CODE)


@app.command("odometry-noise")
def odometry_noise(
    odometries: List[Path] = typer.Argument(..., metavar="ODOMETRY.tum...", help="odometry trajectories (salsa replay writes RUN/odometry.tum)"),
    references: List[Path] = typer.Option(..., "--reference", help="reference TUM trajectory of each odometry file, in order (repeatable)"),
    spacing: float = typer.Option(2.0, min=0.01, help="reference path per step (m): the keyframe spacing, keyframes.min_distance_m"),
    drift_length: float = typer.Option(100.0, min=0.01, help="the longer stretch (m), about the path between two passes of a place"),
    max_time_diff: float = typer.Option(0.01, min=0.0, help="stamp tolerance when pairing poses (s)"),
) -> None:
    """Measure the odometry's per-axis error over keyframe steps and longer stretches (the pose graph's odometry sigmas)."""
    from salsa_core.cli.commands import print_odometry_noise, run_odometry_noise

    print_odometry_noise(_guard(lambda: run_odometry_noise(odometries, references, spacing, drift_length, max_time_diff)))


@app.command("fit-pca")
def fit_pca(
    checkpoint: Path = typer.Argument(..., help="training checkpoint (e.g. RUN/checkpoints/final.pt), or model weights (e.g. salsa_core/weights/salsa.pt) to refit on your own data"),
    out: Path = typer.Option(..., "--out", help="new checkpoint with the fitted PCA (usable as salsa.checkpoint; model weights give model weights)"),
    config: Optional[Path] = typer.Option(None, "--config", help="training YAML whose data: the PCA is fitted on (default: the checkpoint's own recipe)"),
    bags: Optional[List[Path]] = typer.Option(None, "--bag", help=_BAG_HELP),
    references: Optional[List[Path]] = typer.Option(None, "--reference", help="TUM reference of each --bag, in order"),
    topic: str = typer.Option("/points", help="PointCloud2 topic of the --bag sources"),
    max_frames: Optional[int] = typer.Option(None, min=1, help="fit on a random subset of this many frames (default all)"),
    batch_size: int = typer.Option(16, min=1, help="clouds per forward pass"),
    device: Optional[str] = typer.Option(None, help="torch device (default: the config's)"),
    workers: int = typer.Option(0, min=0, help=_DESCRIBE_WORKERS_HELP),
) -> None:
    """Fit the PCA whitening of a trained model on its training descriptors and store it in a checkpoint."""
    from salsa_core.cli.commands import run_fit_pca

    _guard(lambda: run_fit_pca(checkpoint, config, out, bags or [], references or [], topic, max_frames, batch_size, device, workers))


@app.command("export-weights")
def export_weights(
    train_state: Path = typer.Argument(..., help="PCA-fitted training state (salsa fit-pca output), or a model checkpoint whose figures the --evaluation results replace"),
    out: Path = typer.Option(..., "--out", help="model checkpoint to write (salsa_core/weights/salsa.pt is the one the package loads by default)"),
    evaluations: Optional[List[Path]] = typer.Option(None, "--evaluation", help="retrieval.json of a salsa evaluate run, stored in the metadata (repeatable)"),
) -> None:
    """Write a trained model as the compact float16 checkpoint the pipeline and node load (or store newer figures in one)."""
    from salsa_core.cli.commands import run_export_weights

    _guard(lambda: run_export_weights(train_state, out, evaluations or []))


@app.command(
    context_settings={"allow_extra_args": True, "ignore_unknown_options": True},
    options_metavar="BAG [OPTIONS] [--ros-args ...]",
)
def play(ctx: typer.Context) -> None:
    """Publish a bag's PointCloud2 messages into the live ROS 2 graph at real-time rate (needs rclpy).

    Every argument goes to salsa_ros.bag_player:

    BAG                        bag folder, .mcap or .db3 file
    --topic T                  cloud topic in the bag (default: its only one)
    --out-topic T              publish on this topic instead of the bag topic
    --rate R                   speed factor, 1.0 = real time (default 1.0)
    --reliability Q            publisher QoS: reliable (default) or best_effort
    --wait-for-subscribers N   start once N subscribers match (default 0)
    --wait-timeout S           seconds to wait for them (default 30)
    --delay S                  sleep before the first message (default 0)
    --ros-args ...             left to rclpy (e.g. -r __ns:=/robot)

    Ctrl-C or SIGTERM stops the playback before the next message; the exit code is then 128 + the
    signal's number (130 for Ctrl-C).
    """
    from salsa_core.cli.commands import run_play

    code = _guard(lambda: run_play(ctx.args))
    raise typer.Exit(code=code)


def _guard(action):
    """Turn the library's clear errors (bad files, bad values) into a message and exit code 2."""
    try:
        return action()
    except (OSError, ValueError) as error:
        _fail(str(error))


def main() -> None:
    app()


if __name__ == "__main__":
    main()
