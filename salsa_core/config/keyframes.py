"""Keyframe selection settings."""

from __future__ import annotations

from pydantic import Field

from salsa_core.config.base import Section


class KeyframeConfig(Section):
    min_distance_m: float = Field(2.0, ge=0.0, le=100.0, description="new keyframe after this travelled distance from the last one (m)")
    min_rotation_deg: float = Field(15.0, ge=0.0, le=180.0, description="new keyframe after this rotation from the last one (deg)")
    max_time_gap_s: float = Field(10.0, gt=0.0, le=3600.0, description="new keyframe after this time without one (s)")
    accumulate_scans: int = Field(
        1, ge=1, le=50,
        description="keyframe cloud = the last this many registered scans merged in the keyframe's sensor frame through odometry "
        "(scans); 1 = the scan alone (spinning LiDARs), 4 for a Livox-style scanner whose one sweep covers only part of its view",
    )
    voxel_size_m: float = Field(0.5, gt=0.01, le=10.0, description="voxel grid for the points kept per keyframe (m)")
    max_points: int = Field(20000, ge=100, le=1_000_000, description="cap on points kept per keyframe (uniform random subsample beyond it)")
    seed: int = Field(0, ge=0, description="seed of the subsample beyond max_points (combined with the keyframe id)")
