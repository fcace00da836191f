"""KISS-ICP odometry settings (each field maps onto one KISS-ICP 1.3.0 config entry unless noted)."""

from __future__ import annotations

from pydantic import Field, model_validator

from salsa_core.config.base import Section


class OdometryConfig(Section):
    voxel_size_m: float = Field(1.0, gt=0.01, le=10.0, description="KISS-ICP map voxel size, mapping.voxel_size (m)")
    min_range_m: float = Field(1.0, ge=0.0, le=50.0, description="points closer than this are dropped, data.min_range (m)")
    max_range_m: float = Field(100.0, gt=1.0, le=1000.0, description="points farther than this are dropped, data.max_range (m)")
    max_points_per_voxel: int = Field(5, ge=1, le=100, description="KISS-ICP local map points per voxel, mapping.max_points_per_voxel")
    deskew: bool = Field(True, description="motion-compensate with per-point times when the cloud has them, data.deskew")
    max_num_iterations: int = Field(500, ge=1, le=10000, description="ICP iterations per frame, registration.max_num_iterations")
    convergence_criterion: float = Field(1e-3, gt=0.0, le=1.0, description="ICP stops when the update norm is below this, registration.convergence_criterion")
    max_num_threads: int = Field(0, ge=0, le=256, description="KISS-ICP (TBB) threads, 0 = all cores; the first KissOdometry of a process fixes it")
    initial_threshold_m: float = Field(2.0, gt=0.0, le=50.0, description="initial adaptive correspondence threshold, adaptive_threshold.initial_threshold (m)")
    min_motion_th_m: float = Field(0.1, ge=0.0, le=10.0, description="motion below which the threshold is not adapted, adaptive_threshold.min_motion_th (m)")
    fixed_threshold_m: float | None = Field(None, gt=0.0, le=50.0, description="fixed correspondence threshold instead of the adaptive one, adaptive_threshold.fixed_threshold (m); None = adaptive")
    min_points: int = Field(100, ge=1, le=1_000_000, description="frames with fewer finite points inside (min_range_m, max_range_m) are refused with OdometryError (wrapper only)")
    min_sweep_duration_s: float = Field(1e-6, gt=0.0, le=1.0, description="per-point times spanning less than this are treated as absent: no deskew for that frame (s, wrapper only)")

    @model_validator(mode="after")
    def _ranges_ordered(self) -> OdometryConfig:
        if self.min_range_m >= self.max_range_m:
            raise ValueError(f"min_range_m ({self.min_range_m}) must be smaller than max_range_m ({self.max_range_m})")
        return self
