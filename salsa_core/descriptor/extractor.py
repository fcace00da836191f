"""Points -> SALSA descriptors (global + local) with the SALSA network, for use in the pipeline."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from salsa_core.config.salsa import SalsaConfig
from salsa_core.descriptor.checkpoint import CheckpointMetadata, load_checkpoint
from salsa_core.descriptor.model import SalsaModel, SalsaModelConfig, SalsaOutput, VoxelBatch, build_model
from salsa_core.descriptor.preprocess import EmptyCloudError, VoxelizedCloud, voxelize
from salsa_core.descriptor.salsa_descriptor import SalsaDescriptor, SalsaView
from salsa_core.geometry import yaw_matrix

logger = logging.getLogger(__name__)

SHIPPED_WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "salsa.pt"
"""Trained weights shipped with the package (absent until a trained model is released)."""


@dataclass(frozen=True)
class SalsaPreprocessing:
    """What :meth:`DescriptorExtractor.preprocess` removes before voxelizing.

    Attributes:
        ground_height_m: points with z below this (m, sensor frame) go; None keeps all heights.
        crop_radius_m: points farther than this from the sensor (m) go; None keeps all ranges.
        max_voxels: uniform random cap on the voxels; None = no cap.
    """

    ground_height_m: float | None
    crop_radius_m: float | None
    max_voxels: int | None


class DescriptorExtractor:
    """Computes :class:`SalsaDescriptor` s of LiDAR scans.

    Args:
        config: the SALSA settings, or the path of a checkpoint (other settings default).
            Weights come from ``config.checkpoint``; when it is None, from the shipped weights
            (``salsa_core/weights/salsa.pt``); when those are absent, the network gets random
            weights drawn from ``config.seed`` and a warning is logged.
        device: torch device; None uses ``config.device``.

    Attributes:
        weights_path: the weights file loaded (``config.checkpoint``, else the shipped weights); None for random weights.

    Raises:
        FileNotFoundError / CheckpointError: the configured checkpoint is absent or unusable.
        ValueError: the checkpoint's voxel size differs from ``config.voxel_size_m``, or CUDA
            is requested but not available.

    ``config.num_threads`` sets torch's intra-op threads for the whole process. On cores shared
    with other busy processes one thread is faster than two (OpenMP threads wait for each other);
    two threads need ``OMP_WAIT_POLICY=PASSIVE`` in the environment before torch is imported, which
    importing salsa_core sets unless the environment says otherwise (bench/bench_descriptor.py,
    KITTI, load ~5: 9.9 s per scan with the default spinning, 0.31 s passive).
    """

    def __init__(self, config: SalsaConfig | str | Path | None = None, device: str | torch.device | None = None) -> None:
        if config is None:
            config = SalsaConfig()
        elif isinstance(config, (str, Path)):
            config = SalsaConfig(checkpoint=str(config))
        self.config = config
        self.device = torch.device(device if device is not None else config.device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise ValueError(f"SALSA device {self.device} requested but torch sees no CUDA device; set salsa.device: cpu")
        if config.num_threads is not None:
            torch.set_num_threads(config.num_threads)
        self.weights_path = self._weights_file(config)
        self.model, self.metadata = self._load(config)
        recorded = self.metadata.preprocess if config.preprocess_from_checkpoint else {}
        source = recorded or config.model_dump()
        self.preprocessing = SalsaPreprocessing(**{name: source.get(name) for name in ("ground_height_m", "crop_radius_m", "max_voxels")})
        """The ground height, crop radius and voxel cap in use: the checkpoint's training values
        when ``config.preprocess_from_checkpoint`` is set and the checkpoint records them, else
        the config's."""
        self._preprocessing_from_checkpoint = bool(recorded)
        model_voxel = self.model.config.voxel_size_m
        if abs(model_voxel - config.voxel_size_m) > 1e-9:
            raise ValueError(
                f"salsa.voxel_size_m is {config.voxel_size_m} m but the model was built for {model_voxel} m voxels; "
                f"set salsa.voxel_size_m: {model_voxel}"
            )

    @staticmethod
    def _weights_file(config: SalsaConfig) -> Path | None:
        """``salsa.checkpoint``'s file, else the shipped weights; None when neither is set nor shipped."""
        if config.checkpoint is not None:
            return Path(config.checkpoint)
        return SHIPPED_WEIGHTS if SHIPPED_WEIGHTS.is_file() else None

    def _load(self, config: SalsaConfig) -> tuple[SalsaModel, CheckpointMetadata]:
        if self.weights_path is not None:
            loaded = load_checkpoint(self.weights_path, map_location=self.device)
            logger.info("SALSA weights from %s (trained on %s)", loaded.path, loaded.metadata.trained_on)
            return loaded.model, loaded.metadata
        logger.warning(
            "no SALSA weights: salsa.checkpoint is unset and %s does not exist; using RANDOM weights (seed %d), "
            "descriptors will not recognise places",
            SHIPPED_WEIGHTS,
            config.seed,
        )
        model = build_model(SalsaModelConfig(voxel_size_m=config.voxel_size_m), seed=config.seed)
        return model.to(self.device).eval(), CheckpointMetadata()

    def preprocess(self, points: np.ndarray) -> VoxelizedCloud:
        """(N, 3+) float points (m, sensor frame) -> one point per voxel (see ``preprocessing``)."""
        used = self.preprocessing
        return voxelize(
            points,
            voxel_size_m=self.config.voxel_size_m,
            ground_height_m=used.ground_height_m,
            max_voxels=used.max_voxels,
            seed=self.config.seed,
            crop_radius_m=used.crop_radius_m,
        )

    def describe(self, clouds: Sequence[VoxelizedCloud]) -> SalsaOutput:
        """Run the network on voxelized clouds (each with at least one voxel), without gradients."""
        with torch.inference_mode():
            return self.model(VoxelBatch.from_clouds(clouds, self.device))

    def compute(self, points: np.ndarray) -> SalsaDescriptor:
        """Descriptors of one scan.

        Args:
            points: (N, 3) or (N, >3) float x, y, z (extra columns ignored), metres, sensor frame.

        Returns:
            global (pca_dim,) float32 unit vector, keypoints (M, 3) float32 (the kept point of each
            voxel, m, sensor frame), local features (M, local_dim) float32, and the same of the
            scan turned by each of ``config.num_turned_views`` (``SalsaDescriptor.turned``).

        Raises:
            EmptyCloudError: no point is left after zero, non-finite and ground removal.
        """
        return self.compute_batch([points])[0]

    def compute_as_seen(self, points: np.ndarray) -> SalsaDescriptor:
        """:meth:`compute` without the turned views (``turned`` is empty, ``turned_views_shed`` set):
        one network pass instead of ``1 + config.num_turned_views``, for a keyframe described while
        the worker is behind.

        Raises:
            EmptyCloudError: as :meth:`compute`.
        """
        return replace(self.compute_batch([points], turned_views=False)[0], turned_views_shed=bool(self.config.num_turned_views))

    def compute_batch(self, scans: Sequence[np.ndarray], turned_views: bool = True) -> list[SalsaDescriptor]:
        """Descriptors of several scans in one forward pass (see :meth:`compute`), each with its
        views turned by ``config.num_turned_views`` (described in the same pass), or none when
        ``turned_views`` is False.

        Raises:
            EmptyCloudError: a scan has no point left after preprocessing (its index is named).
        """
        turns = self.config.turned_view_yaws_rad if turned_views else ()
        clouds = [self.preprocess(points) for points in scans]
        empty = [index for index, cloud in enumerate(clouds) if len(cloud) == 0]
        if empty:
            raise EmptyCloudError(f"scans {empty} have no point left for SALSA after {self._removal_summary()}")
        turned_clouds = [self.preprocess(_turned(points, yaw)) for points in scans for yaw in turns]
        output = self.describe(clouds + turned_clouds)
        global_descriptors = output.global_descriptor.float().cpu().numpy()
        local_features = [local.float().cpu().numpy() for local in output.local_features_per_cloud()]
        keypoints = [cloud.points.numpy().astype(np.float32, copy=False) for cloud in clouds + turned_clouds]

        def view(row: int, yaw: float) -> SalsaView:
            back = _turned(keypoints[row], -yaw).astype(np.float32)
            return SalsaView(yaw_rad=float(yaw), global_descriptor=global_descriptors[row], keypoints=back, local_features=local_features[row])

        first_turned = len(clouds)
        return [
            SalsaDescriptor(
                global_descriptor=global_descriptors[index],
                keypoints=keypoints[index],
                local_features=local_features[index],
                turned=tuple(view(first_turned + index * len(turns) + k, yaw) for k, yaw in enumerate(turns)),
            )
            for index in range(len(clouds))
        ]

    def _removal_summary(self) -> str:
        """What preprocessing removes and where those values come from, for EmptyCloudError."""
        used = self.preprocessing
        removed = ["zero and non-finite points"]
        if used.ground_height_m is not None:
            removed.append(f"points below z = {used.ground_height_m:g} m")
        if used.crop_radius_m is not None:
            removed.append(f"points farther than {used.crop_radius_m:g} m")
        if self._preprocessing_from_checkpoint:
            source = (
                "the checkpoint's training values; salsa.preprocess_from_checkpoint: false uses salsa.ground_height_m "
                "and salsa.crop_radius_m instead"
            )
        else:
            source = "salsa.ground_height_m and salsa.crop_radius_m"
        return f"removing {', '.join(removed)} ({source}); check that the points are x, y, z in metres in the sensor frame, z up"


def _turned(points: np.ndarray, yaw_rad: float) -> np.ndarray:
    """(N, 3) x, y, z of ``points`` (N, 3+) rotated by ``yaw_rad`` about z (extra columns dropped)."""
    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    return xyz @ yaw_matrix(yaw_rad).T
