"""The data recipe of a TrainConfig (``data:``) turned into a training set, and a run from it."""

from __future__ import annotations

import logging
from pathlib import Path

from salsa_core.config.odometry import OdometryConfig
from salsa_core.config.train import DataSourceConfig, TrainConfig
from salsa_core.sim.render_pool import RenderPool
from salsa_core.stopping import StopRequest
from salsa_core.train.bag_data import reference_bag_sequence, weak_label_bag_sequence, weak_label_triplets
from salsa_core.train.datasets import KittiScanSequence, MergedScanSequence, ScanSequence, TrainingSet
from salsa_core.train.sim_data import simulated_sequence, simulation_for
from salsa_core.train.trainer import TrainResult, train

logger = logging.getLogger(__name__)


def load_source(source: DataSourceConfig, odometry: OdometryConfig, pool: RenderPool | None = None) -> ScanSequence:
    """One sequence of the recipe (bags are read into memory; weak labels run KISS-ICP; simulated
    drives are rendered by ``pool``, None = this process), its clouds merged over
    ``source.accumulate`` scans when that is above 1."""
    if source.accumulate == 1:
        return _single_scans(source, odometry, source.step, pool)
    step = source.step if source.kind == "sim" else 1
    return MergedScanSequence(_single_scans(source, odometry, 1, pool), source.accumulate, step)


def _single_scans(source: DataSourceConfig, odometry: OdometryConfig, step: int, pool: RenderPool | None) -> ScanSequence:
    if source.kind == "kitti":
        return KittiScanSequence(source.path, name=source.name, place=source.place)
    if source.kind == "bag":
        return reference_bag_sequence(source.path, source.reference, source.topic, source.name, source.place, source.max_points)
    if source.kind == "sim":
        config = simulation_for(source.preset, source.seed, source.sensor, source.overrides)
        name = source.name or f"sim_{source.preset}_{source.sensor or 'preset'}_seed{source.seed}"
        return simulated_sequence(config, name, source.place, step, pool=pool)
    return weak_label_bag_sequence(source.path, odometry, source.topic, source.name, source.max_points)


def effective_config(config: TrainConfig) -> TrainConfig:
    """``config`` with the weak-label triplet rules when any source is ``bag_weak``."""
    if not any(source.kind == "bag_weak" for source in config.data):
        return config
    return config.model_copy(update={"triplets": weak_label_triplets(config.triplets, config.weak_positive_window_s, config.weak_negative_window_s)})


def build_training_set(config: TrainConfig, odometry: OdometryConfig | None = None) -> TrainingSet:
    """Every source of ``config.data`` as one training set.

    Raises:
        ValueError: ``config.data`` is empty.
    """
    if not config.data:
        raise ValueError("the training config lists no data; add entries under 'data:' (kind kitti, bag, bag_weak or sim)")
    odometry = odometry or OdometryConfig()
    with RenderPool(config.render_workers) as pool:
        sequences = [load_source(source, odometry, pool) for source in config.data]
    for sequence in sequences:
        logger.info("training sequence %s (place %s): %d scans", sequence.name, sequence.place, len(sequence))
    return TrainingSet(sequences)


def run_training(
    config: TrainConfig,
    out_dir: str | Path,
    resume: bool = True,
    odometry: OdometryConfig | None = None,
    command: str | None = None,
    stop: StopRequest | None = None,
) -> TrainResult:
    """Train the SALSA model of ``config.model`` on the recipe ``config.data``.

    Args:
        config: the run (data, model, triplets, losses, augmentation, optimisation).
        out_dir: run folder (see :func:`salsa_core.train.trainer.train`).
        resume: continue from the newest checkpoint in ``out_dir`` (see ``train``).
        odometry: KISS-ICP settings for ``bag_weak`` sources; None = defaults.
        command: the command line that started the run, stored in the checkpoint metadata.
        stop: when to stop early with a resumable checkpoint (time limit, SIGINT, SIGTERM); None = never.
    """
    training_set = build_training_set(config, odometry)
    metadata = {"command": command} if command else {}
    return train(effective_config(config), training_set, out_dir, resume=resume, metadata=metadata, stop=stop)
