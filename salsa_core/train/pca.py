"""Fit the whitening (PCA or learned) of a trained model on its (pre-PCA) training descriptors."""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn

from salsa_core.config.train import TrainConfig, TrainPreprocessConfig, WhiteningConfig
from salsa_core.descriptor.checkpoint import STORED_DTYPES, save_checkpoint, to_stored_precision
from salsa_core.train.checkpoint import chain_commands, is_train_state, load_model_weights, load_trained_model, save_train_state
from salsa_core.train.datasets import TrainingSet
from salsa_core.train.frame_descriptors import describe_frames

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class PcaFit:
    """What a PCA fit used.

    Attributes:
        num_descriptors: training descriptors the whitening was fitted on.
        in_dim: descriptor size before PCA.
        out_dim: descriptor size after PCA.
        method: ``WhiteningConfig.method`` (pca or learned).
        num_pairs: pairs of frames of one place the learned whitening was fitted on (0 for pca).
        checkpoint: the written checkpoint, when one was written.
    """

    num_descriptors: int
    in_dim: int
    out_dim: int
    method: str = "pca"
    num_pairs: int = 0
    checkpoint: Path | None = None

    def record(self, training_set: TrainingSet, command: str) -> dict:
        """The fit as checkpoint metadata (``pca``): frames, method, pairs, data and command."""
        return {"num_descriptors": self.num_descriptors, "method": self.method, "num_pairs": self.num_pairs,
                "data": training_set.describe(), "command": command}


def whitening_pairs(training_set: TrainingSet, frames: np.ndarray, config: WhiteningConfig) -> np.ndarray:
    """Pairs of ``frames`` that show one place, for the learned whitening.

    Two frames pair when they share a place (world frame), lie within ``config.pair_radius_m``
    and come from different sequences or from one at least ``config.min_pair_time_gap_s`` apart.

    Returns:
        (P, 2) int64 row indices into ``frames``, each pair once.
    """
    frames = np.asarray(frames, dtype=np.int64)
    places, sequences, stamps = training_set.places[frames], training_set.sequence_of[frames], training_set.stamps[frames]
    found = [np.zeros((0, 2), dtype=np.int64)]
    for place in np.unique(places):
        rows = np.flatnonzero(places == place)
        close = cKDTree(training_set.positions[frames[rows]]).query_pairs(config.pair_radius_m, output_type="ndarray")
        pairs = rows[close.reshape(-1, 2)]
        apart = (sequences[pairs[:, 0]] != sequences[pairs[:, 1]]) | (np.abs(stamps[pairs[:, 0]] - stamps[pairs[:, 1]]) >= config.min_pair_time_gap_s)
        found.append(pairs[apart])
    return np.concatenate(found)


def fit_model_pca(
    model: nn.Module,
    training_set: TrainingSet,
    preprocess: TrainPreprocessConfig,
    max_frames: int | None = None,
    batch_size: int = 16,
    device: torch.device | str = "cpu",
    seed: int = 0,
    whitening: WhiteningConfig = WhiteningConfig(),
    workers: int = 1,
) -> PcaFit:
    """Describe training frames (no augmentation) and fit ``model.pca`` on them, in place.

    Args:
        model: a model with the SalsaModel interface and a ``pca`` PcaWhitening module.
        training_set: the frames (normally the model's own training data).
        preprocess: the preprocessing the model was trained with.
        max_frames: fit on a uniform random subset of this many frames; None = all.
        batch_size: clouds per forward pass.
        device: where the forward passes run.
        seed: seed of the frame subset.
        whitening: PCA whitening, or the learned one on :func:`whitening_pairs` of the frames.
        workers: processes that describe the frames on the CPU (0 = one per core; see
            :func:`~salsa_core.train.frame_descriptors.describe_frames`).

    Raises:
        ValueError: fewer frames than the PCA output size + 1, no pair for the learned whitening,
            or negative ``workers``.
    """
    frames = np.arange(len(training_set))
    if max_frames is not None and max_frames < len(frames):
        frames = np.sort(np.random.default_rng(seed).choice(frames, size=max_frames, replace=False))
    out_dim, in_dim = model.pca.weight.shape
    if len(frames) <= out_dim:
        raise ValueError(f"a {out_dim}-d PCA needs more than {out_dim} frames, got {len(frames)}; add training data")
    pairs = None
    if whitening.method == "learned":
        pairs = whitening_pairs(training_set, frames, whitening)
        if len(pairs) == 0:
            raise ValueError(
                f"the learned whitening found no two frames of one place within {whitening.pair_radius_m:g} m and "
                f"{whitening.min_pair_time_gap_s:g} s apart; add data with revisits or set whitening.method: pca"
            )
    model.to(device)
    descriptors = describe_frames(model, training_set, frames, preprocess, batch_size, device, progress="PCA descriptors", workers=workers)
    if pairs is None:
        model.pca.fit(descriptors)
    else:
        model.pca.fit_learned(descriptors, pairs, whitening.shrinkage)
    num_pairs = 0 if pairs is None else len(pairs)
    logger.info("%s whitening %d -> %d fitted on %d descriptors (%d pairs)", whitening.method, in_dim, out_dim, len(frames), num_pairs)
    return PcaFit(num_descriptors=len(frames), in_dim=in_dim, out_dim=out_dim, method=whitening.method, num_pairs=num_pairs)


def fit_pca(
    checkpoint: str | Path,
    training_set: TrainingSet,
    out: str | Path,
    max_frames: int | None = None,
    batch_size: int = 16,
    device: str = "cpu",
    command: str = "",
    whitening: WhiteningConfig = WhiteningConfig(),
    workers: int = 1,
) -> PcaFit:
    """Load a trained model, fit its whitening on ``training_set`` (described by up to ``workers``
    processes, see :func:`fit_model_pca`), write the result to ``out``.

    ``checkpoint`` is a training state or a model checkpoint (e.g. the shipped weights, refitted
    on the user's own sensor data without training). A training state gives a training state like
    it, with the fitted PCA in its model weights and ``metadata["pca"]`` describing the fit
    (frames, method, pairs, data and ``command``). A model checkpoint gives a model checkpoint (float16, the PCA float32) with the
    same training record, ``extra["pca"]`` describing the new fit, ``command`` appended, and no
    evaluation figures (they were measured with the old whitening).

    Raises:
        TrainStateError: ``checkpoint`` is neither a training state of a SALSA model nor a model checkpoint.
        ValueError: too few frames, no pair for the learned whitening, or negative ``workers``.
    """
    if not is_train_state(checkpoint):
        return _fit_model_checkpoint_pca(checkpoint, training_set, out, max_frames, batch_size, device, command, whitening, workers)
    model, state = load_trained_model(checkpoint)
    preprocess = TrainConfig.model_validate(state.train_config).preprocess
    fit = fit_model_pca(model, training_set, preprocess, max_frames, batch_size, device, whitening=whitening, workers=workers)
    metadata = {**state.metadata, "pca": fit.record(training_set, command)}
    written = save_train_state(out, replace(state, model_state={k: v.cpu() for k, v in model.state_dict().items()}, metadata=metadata))
    return replace(fit, checkpoint=written)


def _fit_model_checkpoint_pca(checkpoint, training_set, out, max_frames, batch_size, device, command, whitening, workers) -> PcaFit:
    """:func:`fit_pca` of a model checkpoint."""
    loaded = load_model_weights(checkpoint)
    preprocess = TrainPreprocessConfig.model_validate(loaded.metadata.preprocess)
    fit = fit_model_pca(loaded.model, training_set, preprocess, max_frames, batch_size, device, whitening=whitening, workers=workers)
    metadata = replace(
        loaded.metadata,
        command=chain_commands(loaded.metadata.command, command),
        evaluation={},
        pca_fitted=True,
        extra={**loaded.metadata.extra, "pca": fit.record(training_set, command), "weights_dtype": STORED_DTYPES},
    )
    written = save_checkpoint(out, to_stored_precision(loaded.model.cpu()), metadata)
    return replace(fit, checkpoint=written)
