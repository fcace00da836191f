"""Resumable training state on disk: model, optimiser, schedule, progress and the run's config.

A state written between subsets resumes with the next subset's mining. One written mid-subset
(a run stopped early, :mod:`salsa_core.stopping`) also holds that subset's mined triplets
and every process's torch random state, so the rest of the subset trains as it would have.

Files are written atomically (temporary file + rename) and read with
``torch.load(weights_only=True, map_location=...)``: they hold only tensors and plain types.
"""

from __future__ import annotations

import logging
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from salsa_core.descriptor.checkpoint import TRAIN_STATE_FORMAT, CheckpointError, LoadedCheckpoint, load_checkpoint
from salsa_core.descriptor.model import SalsaModel, SalsaModelConfig
from salsa_core.train.mining import MiningResult, Triplet

logger = logging.getLogger(__name__)

TRAIN_STATE_VERSION = 1
_PERIODIC_PREFIX = "step_"


class TrainStateError(ValueError):
    """A training-state file is missing keys, of another format or of an unknown version."""


@dataclass(frozen=True)
class TrainProgress:
    """Where a run stands: the next subset (or batch of a subset) to train and the steps taken so far.

    Attributes:
        epoch: 0-based epoch of the next subset.
        subset: 0-based index of the next subset within that epoch.
        step: scheduler steps taken (trained or skipped batches).
        batch: 0-based next batch of that subset; above 0 only in a state written mid-subset.
    """

    epoch: int = 0
    subset: int = 0
    step: int = 0
    batch: int = 0


@dataclass(frozen=True)
class SubsetResume:
    """What a state written mid-subset holds to train the rest of that subset exactly.

    Attributes:
        mined: the subset's mining result (its triplets, in mining order, and counts).
        rng_states: per process, in rank order, torch's random state when the run stopped:
            ``{"cpu": ByteTensor}``, plus ``"cuda"`` (the process's device) on CUDA.
    """

    mined: MiningResult
    rng_states: list[dict[str, torch.Tensor]]


@dataclass(frozen=True)
class TrainState:
    """A training state read back from disk.

    Attributes:
        model_state: the model's state_dict.
        model_config: the model's hyperparameters (SalsaModelConfig.to_dict()), or {}.
        optimizer_state: Adam's state_dict.
        scheduler_state: the one-cycle schedule's state_dict.
        progress: the next subset to train.
        train_config: the TrainConfig of the run (model_dump, JSON types).
        metadata: free-form run description (data recipe, command, figures).
        subset: the subset in progress when ``progress.batch`` > 0, else None.
        epoch_losses: total losses of the trained steps so far in the epoch of ``progress`` (or
            in the last epoch, once the run is done), so that a resumed run reports the same mean.
    """

    model_state: dict[str, torch.Tensor]
    model_config: dict[str, Any]
    optimizer_state: dict[str, Any]
    scheduler_state: dict[str, Any]
    progress: TrainProgress
    train_config: dict[str, Any]
    metadata: dict[str, Any]
    subset: SubsetResume | None = None
    epoch_losses: tuple[float, ...] = ()


def model_config_of(model: nn.Module) -> dict[str, Any]:
    """``model.config.to_dict()`` when the model has one (SalsaModel), else {}."""
    config = getattr(model, "config", None)
    return config.to_dict() if hasattr(config, "to_dict") else {}


def save_train_state(path: str | Path, state: TrainState) -> Path:
    """Write ``state`` atomically to ``path``; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": TRAIN_STATE_FORMAT,
        "version": TRAIN_STATE_VERSION,
        "model_state": state.model_state,
        "model_config": state.model_config,
        "optimizer_state": state.optimizer_state,
        "scheduler_state": state.scheduler_state,
        "progress": asdict(state.progress),
        "train_config": state.train_config,
        "metadata": state.metadata,
        "subset": None if state.subset is None else _subset_payload(state.subset),
        "epoch_losses": list(state.epoch_losses),
    }
    temporary = path.with_name(path.name + ".tmp")
    torch.save(payload, temporary)
    os.replace(temporary, path)
    return path


def is_train_state(path: str | Path) -> bool:
    """Whether ``path`` holds a training state (rather than a model checkpoint or anything else)."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:  # torch raises several types for missing, foreign or corrupt files; the loaders say why
        return False
    return isinstance(payload, dict) and payload.get("format") == TRAIN_STATE_FORMAT


def load_model_weights(path: str | Path) -> LoadedCheckpoint:
    """The model checkpoint at ``path``, for a command that takes a training state or model weights
    and found no training state there.

    Raises:
        FileNotFoundError: no such file.
        TrainStateError: not a model checkpoint either (the loader's reason included).
    """
    try:
        return load_checkpoint(path)
    except CheckpointError as error:
        raise TrainStateError(f"{path} is neither a SALSA training state nor a model checkpoint: {error}") from None


def chain_commands(*commands: str) -> str:
    """The command lines that made a checkpoint, in order, joined by `` && `` (empty ones left out)."""
    return " && ".join(command for command in commands if command)


def load_train_state(path: str | Path, map_location: str | torch.device = "cpu") -> TrainState:
    """Read a training state written by :func:`save_train_state`.

    Raises:
        FileNotFoundError: no such file.
        TrainStateError: not a training state, or of an unknown version.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"training state {path} not found")
    payload = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(payload, dict) or payload.get("format") != TRAIN_STATE_FORMAT:
        raise TrainStateError(f"{path} is not a SALSA training state (format {TRAIN_STATE_FORMAT!r}); pass a file from <out>/checkpoints/")
    if payload.get("version") != TRAIN_STATE_VERSION:
        raise TrainStateError(f"{path} has training-state version {payload.get('version')}, this code reads {TRAIN_STATE_VERSION}")
    return TrainState(
        model_state=payload["model_state"],
        model_config=payload["model_config"],
        optimizer_state=payload["optimizer_state"],
        scheduler_state=payload["scheduler_state"],
        progress=TrainProgress(**payload["progress"]),
        train_config=payload["train_config"],
        metadata=payload["metadata"],
        subset=None if payload.get("subset") is None else _subset_from_payload(payload["subset"]),
        epoch_losses=tuple(payload.get("epoch_losses", ())),
    )


def _subset_payload(subset: SubsetResume) -> dict[str, Any]:
    mined = subset.mined
    triplets = torch.tensor([[t.query, t.positive, t.negative] for t in mined.triplets], dtype=torch.int64).reshape(-1, 3)
    return {
        "triplets": triplets,
        "num_queries": mined.num_queries,
        "num_without_negative": mined.num_without_negative,
        "num_easy": mined.num_easy,
        "rng_states": subset.rng_states,
    }


def _subset_from_payload(payload: dict[str, Any]) -> SubsetResume:
    mined = MiningResult(
        triplets=tuple(Triplet(*row) for row in payload["triplets"].tolist()),
        num_queries=payload["num_queries"],
        num_without_negative=payload["num_without_negative"],
        num_easy=payload["num_easy"],
    )
    return SubsetResume(mined=mined, rng_states=payload["rng_states"])


def periodic_path(directory: str | Path, step: int) -> Path:
    """``directory/step_NNNNNNNN.pt``: the periodic checkpoint after ``step`` scheduler steps."""
    return Path(directory) / f"{_PERIODIC_PREFIX}{step:08d}.pt"


def periodic_checkpoints(directory: str | Path) -> list[Path]:
    """Periodic checkpoints in ``directory``, oldest first."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    return sorted(directory.glob(f"{_PERIODIC_PREFIX}*.pt"))


def prune_checkpoints(directory: str | Path, keep: int) -> None:
    """Delete all but the ``keep`` newest periodic checkpoints."""
    for old in periodic_checkpoints(directory)[:-keep]:
        old.unlink()
        logger.debug("removed old checkpoint %s", old)


def load_trained_model(checkpoint: str | Path, map_location: str | torch.device = "cpu") -> tuple[SalsaModel, TrainState]:
    """The SALSA model of a training state, with its weights, in eval mode.

    Raises:
        TrainStateError: not a training state, or it holds no SALSA model config (a stand-in model).
    """
    state = load_train_state(checkpoint, map_location)
    if not state.model_config:
        raise TrainStateError(f"{checkpoint} holds no SALSA model config; it was trained with another model class")
    model = SalsaModel(SalsaModelConfig.from_dict(state.model_config)).to(map_location)
    model.load_state_dict(state.model_state)
    return model.eval(), state
