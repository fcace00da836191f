"""KISS-ICP odometry settings."""

from __future__ import annotations

from pydantic import Field

from salsa_core.config.base import Section


class OdometryConfig(Section):
    voxel_size_m: float = Field(1.0, gt=0.01, le=10.0, description="KISS-ICP map voxel size (m)")
    min_range_m: float = Field(1.0, ge=0.0, le=50.0, description="points closer than this are dropped (m)")
    max_range_m: float = Field(100.0, gt=1.0, le=1000.0, description="points farther than this are dropped (m)")
    max_points_per_voxel: int = Field(5, ge=1, le=100, description="KISS-ICP local map points per voxel")
    deskew: bool = Field(True, description="motion-compensate with per-point times when the cloud has them")
    max_num_iterations: int = Field(500, ge=1, le=10000, description="ICP iterations per frame")
    convergence_criterion: float = Field(1e-3, gt=0.0, le=1.0, description="ICP stop when the update is below this")
    initial_threshold_m: float = Field(2.0, gt=0.0, le=50.0, description="initial adaptive correspondence threshold (m)")
    min_motion_th_m: float = Field(0.1, ge=0.0, le=10.0, description="motion below which the threshold is not adapted (m)")
