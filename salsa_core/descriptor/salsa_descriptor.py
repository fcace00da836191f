"""The SALSA place descriptor as the rest of the pipeline sees it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from salsa_core.types import DescriptorMatch, PlaceDescriptor


@dataclass(frozen=True)
class SalsaDescriptor:
    """Global and local SALSA descriptors of one scan.

    Attributes:
        global_descriptor: (D,) float32, L2-normalised (D = 256 after PCA whitening, 512 without).
        keypoints: (M, 3) float32 voxel coordinates in metres, sensor frame.
        local_features: (M, 16) float32 local descriptor per keypoint.
    """

    global_descriptor: np.ndarray
    keypoints: np.ndarray
    local_features: np.ndarray

    @property
    def retrieval_key(self) -> np.ndarray:
        return self.global_descriptor

    def compare(self, other: PlaceDescriptor) -> DescriptorMatch:
        """L2 distance between the global descriptors; SALSA gives no yaw estimate."""
        return DescriptorMatch(distance=float(np.linalg.norm(self.global_descriptor - other.retrieval_key)))
