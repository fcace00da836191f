"""SALSA descriptor settings."""

from __future__ import annotations

import numpy as np
from pydantic import Field

from salsa_core.config.base import Section


class SalsaConfig(Section):
    checkpoint: str | None = Field(None, description="checkpoint file; None loads the weights shipped in the package (random weights, with a warning, until trained ones ship)")
    device: str = Field("cpu", pattern=r"^(cpu|cuda(:\d+)?)$", description="torch device")
    preprocess_from_checkpoint: bool = Field(
        True, description="use the ground height, crop radius and voxel cap the weights were trained with, when the checkpoint records them, instead of the three fields below"
    )
    ground_height_m: float = Field(-1.5, ge=-10.0, le=10.0, description="points with z below this (sensor frame) are removed (m)")
    crop_radius_m: float | None = Field(None, gt=1.0, le=1000.0, description="points farther than this from the sensor are removed (m); None = no crop")
    max_voxels: int | None = Field(None, ge=100, description="cap on input voxels (uniform subsample); None = no cap")
    voxel_size_m: float = Field(0.5, gt=0.01, le=5.0, description="input voxel size (m)")
    num_threads: int | None = Field(
        1, ge=1, le=256,
        description="torch CPU threads of the whole process (descriptor and SpectralGV/RANSAC verification); "
        "1 measured fastest on 2 cores shared with odometry; None = torch default (one per core)",
    )
    num_turned_views: int = Field(
        1, ge=0, le=7,
        description="query views: each keyframe is also described turned about the sensor z axis by k * 360 / (n + 1) degrees, "
        "k = 1..n (n = 1: 180), and a database entry matches through the closest view, so that revisits in the opposite "
        "direction are found; each view costs one more network pass per keyframe; 0 = the scan as seen only",
    )
    seed: int = Field(0, ge=0, description="seed of the random weights used when no checkpoint exists, and of the max_voxels subsample")

    @property
    def turned_view_yaws_rad(self) -> list[float]:
        """The turns of the query views (rad): k * 2 pi / (n + 1), k = 1..n."""
        count = self.num_turned_views
        return [2.0 * np.pi * k / (count + 1) for k in range(1, count + 1)]
