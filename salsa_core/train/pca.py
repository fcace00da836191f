"""Fit the PCA whitening of a trained model on its (pre-PCA) training descriptors."""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from salsa_core.config.train import TrainConfig, TrainPreprocessConfig
from salsa_core.descriptor.checkpoint import save_checkpoint
from salsa_core.train.batches import describe_frames
from salsa_core.train.checkpoint import chain_commands, is_train_state, load_model_weights, load_trained_model, save_train_state
from salsa_core.train.datasets import TrainingSet

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class PcaFit:
    """What a PCA fit used.

    Attributes:
        num_descriptors: training descriptors the whitening was fitted on.
        in_dim: descriptor size before PCA.
        out_dim: descriptor size after PCA.
        checkpoint: the written checkpoint, when one was written.
    """

    num_descriptors: int
    in_dim: int
    out_dim: int
    checkpoint: Path | None = None


def fit_model_pca(
    model: nn.Module,
    training_set: TrainingSet,
    preprocess: TrainPreprocessConfig,
    max_frames: int | None = None,
    batch_size: int = 16,
    device: torch.device | str = "cpu",
    seed: int = 0,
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

    Raises:
        ValueError: fewer frames than the PCA output size + 1.
    """
    frames = np.arange(len(training_set))
    if max_frames is not None and max_frames < len(frames):
        frames = np.sort(np.random.default_rng(seed).choice(frames, size=max_frames, replace=False))
    out_dim, in_dim = model.pca.weight.shape
    if len(frames) <= out_dim:
        raise ValueError(f"a {out_dim}-d PCA needs more than {out_dim} frames, got {len(frames)}; add training data")
    model.to(device)
    descriptors = describe_frames(model, training_set, frames, preprocess, batch_size, device, progress="PCA descriptors")
    model.pca.fit(descriptors)
    logger.info("PCA %d -> %d fitted on %d descriptors", in_dim, out_dim, len(frames))
    return PcaFit(num_descriptors=len(frames), in_dim=in_dim, out_dim=out_dim)


def fit_pca(
    checkpoint: str | Path,
    training_set: TrainingSet,
    out: str | Path,
    max_frames: int | None = None,
    batch_size: int = 16,
    device: str = "cpu",
    command: str = "",
) -> PcaFit:
    """Load a trained model, fit its PCA on ``training_set``, write the result to ``out``.

    ``checkpoint`` is a training state or a model checkpoint (e.g. the shipped weights, refitted
    on the user's own sensor data without training). A training state gives a training state like
    it, with the fitted PCA in its model weights and ``metadata["pca"]`` describing the fit
    (frames, data and ``command``). A model checkpoint gives a float16 model checkpoint with the
    same training record, ``extra["pca"]`` describing the new fit, ``command`` appended, and no
    evaluation figures (they were measured with the old whitening).

    Raises:
        TrainStateError: ``checkpoint`` is neither a training state of a SALSA model nor a model checkpoint.
        ValueError: too few frames.
    """
    if not is_train_state(checkpoint):
        return _fit_model_checkpoint_pca(checkpoint, training_set, out, max_frames, batch_size, device, command)
    model, state = load_trained_model(checkpoint)
    preprocess = TrainConfig.model_validate(state.train_config).preprocess
    fit = fit_model_pca(model, training_set, preprocess, max_frames, batch_size, device)
    metadata = {**state.metadata, "pca": {"num_descriptors": fit.num_descriptors, "data": training_set.describe(), "command": command}}
    written = save_train_state(out, replace(state, model_state={k: v.cpu() for k, v in model.state_dict().items()}, metadata=metadata))
    return replace(fit, checkpoint=written)


def _fit_model_checkpoint_pca(checkpoint, training_set, out, max_frames, batch_size, device, command) -> PcaFit:
    """:func:`fit_pca` of a model checkpoint."""
    loaded = load_model_weights(checkpoint)
    preprocess = TrainPreprocessConfig.model_validate(loaded.metadata.preprocess)
    fit = fit_model_pca(loaded.model, training_set, preprocess, max_frames, batch_size, device)
    record = {"num_descriptors": fit.num_descriptors, "data": training_set.describe(), "command": command}
    metadata = replace(
        loaded.metadata,
        command=chain_commands(loaded.metadata.command, command),
        evaluation={},
        pca_fitted=True,
        extra={**loaded.metadata.extra, "pca": record},
    )
    written = save_checkpoint(out, loaded.model.cpu().half(), metadata)
    return replace(fit, checkpoint=written)
