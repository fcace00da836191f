"""SALSA model checkpoints: one file with the model config, the weights (PCA included) and metadata.

Files hold only tensors and plain Python types, are written atomically, and are read with
``torch.load(weights_only=True, map_location=...)``. Training states written by
``salsa_core.train.checkpoint`` (format ``salsa-train-state``) are read too.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import torch

from salsa_core.descriptor.model import SalsaModel, SalsaModelConfig

logger = logging.getLogger(__name__)

CHECKPOINT_FORMAT = "salsa-model"
CHECKPOINT_VERSION = 1
TRAIN_STATE_FORMAT = "salsa-train-state"
"""The format of `salsa train`'s resumable states (salsa_core.train.checkpoint), told apart from weights here."""


class CheckpointError(ValueError):
    """A checkpoint is not a SALSA checkpoint, or its weights do not fit the model it describes."""


@dataclass(frozen=True)
class CheckpointMetadata:
    """Where the weights come from and how good they are.

    Attributes:
        trained_on: the training data (datasets, sequences, sensor).
        command: the command that produced the weights.
        evaluation: named evaluation figures (e.g. ``"kitti00_recall@1": 0.97``).
        pca_fitted: True when the PCA whitening was fitted on descriptors of this model.
        preprocess: how the training clouds were prepared (``ground_height_m``,
            ``crop_radius_m``, ``max_voxels``, ``voxel_size_m``); empty when unknown.
        source: provenance, e.g. a converted upstream file or a training run folder.
        created: ISO 8601 UTC time the file was written.
        extra: any other keys found in the file's metadata.
    """

    trained_on: str = "nothing (random weights)"
    command: str = ""
    evaluation: dict[str, float] = field(default_factory=dict)
    pca_fitted: bool = False
    preprocess: dict[str, Any] = field(default_factory=dict)
    source: str = ""
    created: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> CheckpointMetadata:
        """Known keys become fields; the others are kept in ``extra``."""
        known = {f.name for f in fields(cls)} - {"extra"}
        extra = {**dict(data.get("extra", {})), **{key: value for key, value in data.items() if key not in known | {"extra"}}}
        return cls(**{key: value for key, value in data.items() if key in known}, extra=extra)


@dataclass(frozen=True)
class LoadedCheckpoint:
    """A model rebuilt from a checkpoint file.

    Attributes:
        model: the network with the file's weights, in eval mode, on the requested device.
        metadata: the file's metadata.
        path: the file.
    """

    model: SalsaModel
    metadata: CheckpointMetadata
    path: Path


def load_weights(model: torch.nn.Module, state_dict: Mapping[str, torch.Tensor], source: str) -> None:
    """Copy ``state_dict`` into ``model``, refusing any missing, unexpected or misshapen key.

    Raises:
        CheckpointError: the message lists every mismatched key (with both shapes).
    """
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(expected))
    misshapen = sorted(
        f"{key}: file {tuple(state_dict[key].shape)} vs model {tuple(expected[key].shape)}"
        for key in set(expected) & set(state_dict)
        if tuple(state_dict[key].shape) != tuple(expected[key].shape)
    )
    if missing or unexpected or misshapen:
        lines = [f"{source} does not match the SALSA architecture it declares:"]
        for title, keys in (("missing keys", missing), ("unexpected keys", unexpected), ("shape mismatches", misshapen)):
            if keys:
                lines.append(f"  {title} ({len(keys)}): " + ", ".join(keys[:20]) + (" ..." if len(keys) > 20 else ""))
        lines.append("  use a checkpoint written for this model config, or convert upstream files with convert_upstream")
        raise CheckpointError("\n".join(lines))
    model.load_state_dict(state_dict, strict=True)


STORED_DTYPES = "float16, PCA whitening float32"
"""How :func:`to_stored_precision` keeps a model (``metadata.extra["weights_dtype"]`` of exported weights)."""


def to_stored_precision(model: SalsaModel) -> SalsaModel:
    """Cast ``model`` in place for a small file: the network in float16, the PCA whitening in float32.

    The whitening's weight and bias are large (up to about 1e5 for descriptors that differ
    little) and nearly cancel in ``W x + b``; in float16 they overflow or round away the small
    differences retrieval depends on. Loading widens everything to float32 again.
    """
    for child in model.children():
        if child is model.pca:
            child.float()
        else:
            child.half()
    return model


def save_checkpoint(path: str | Path, model: SalsaModel, metadata: CheckpointMetadata) -> Path:
    """Write ``model`` (config + weights, PCA included) and ``metadata`` atomically to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not metadata.created:
        metadata = CheckpointMetadata(**{**asdict(metadata), "created": datetime.now(timezone.utc).isoformat(timespec="seconds")})
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "model_config": model.config.to_dict(),
        "state_dict": {key: value.detach().cpu() for key, value in model.state_dict().items()},
        "metadata": metadata.to_dict(),
    }
    temporary = path.with_name(path.name + ".tmp")
    torch.save(payload, temporary)
    os.replace(temporary, path)
    logger.info("wrote SALSA checkpoint %s (%s)", path, metadata.trained_on)
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> LoadedCheckpoint:
    """Rebuild the model stored in ``path`` on ``map_location``.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: not a SALSA checkpoint (or training state), an unknown version, an
            invalid model config, or weights that do not fit it (the mismatched keys are named).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"SALSA checkpoint {path} not found; set salsa.checkpoint to an existing file")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:  # torch raises several types for foreign or corrupt files
        raise CheckpointError(f"{path} cannot be read as a weights-only torch file: {error}") from None
    if not isinstance(payload, dict):
        raise CheckpointError(f"{path} is not a SALSA checkpoint (a {type(payload).__name__}, not a dict)")
    if payload.get("format") == TRAIN_STATE_FORMAT:
        _require_entries(payload, ("model_state", "model_config"), path)
        state_dict, config_data, metadata_data = payload["model_state"], payload["model_config"], payload.get("metadata", {})
        sequences = ", ".join(f"{entry.get('name')} ({entry.get('scans')} scans)" for entry in metadata_data.get("data", []))
        metadata_data = {
            "preprocess": dict(payload.get("train_config", {}).get("preprocess", {})),
            "trained_on": f"training run: {sequences or 'unknown data'}",
            "pca_fitted": bool(metadata_data.get("pca")),
            **metadata_data,
        }
    elif payload.get("format") == CHECKPOINT_FORMAT:
        if payload.get("version") != CHECKPOINT_VERSION:
            raise CheckpointError(f"{path} has checkpoint version {payload.get('version')}; this code reads {CHECKPOINT_VERSION}")
        _require_entries(payload, ("state_dict", "model_config"), path)
        state_dict, config_data, metadata_data = payload["state_dict"], payload["model_config"], payload.get("metadata", {})
    else:
        raise CheckpointError(
            f"{path} is not a SALSA checkpoint (format {payload.get('format')!r}); upstream SALSA .pth files "
            "must first be converted with salsa_core.descriptor.convert_upstream"
        )
    try:
        config = SalsaModelConfig.from_dict(dict(config_data))
    except (TypeError, ValueError) as error:
        raise CheckpointError(f"{path} holds an invalid model config: {error}") from None
    model = SalsaModel(config)
    load_weights(model, state_dict, str(path))
    model.to(map_location).eval()
    return LoadedCheckpoint(model=model, metadata=CheckpointMetadata.from_dict(metadata_data), path=path)


def _require_entries(payload: Mapping[str, Any], names: tuple[str, ...], path: Path) -> None:
    """Raise CheckpointError naming the entries of ``names`` that ``payload`` lacks."""
    missing = [name for name in names if name not in payload]
    if missing:
        raise CheckpointError(
            f"{path} is a {payload.get('format')} file without its {', '.join(missing)}; it is incomplete: "
            "write it again (salsa export-weights, or salsa train for a training state)"
        )
