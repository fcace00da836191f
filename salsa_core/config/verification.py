"""Verification settings: ICP gates (baseline), SpectralGV, RANSAC and final gates (SALSA)."""

from __future__ import annotations

from pydantic import Field

from salsa_core.config.base import Section


class IcpConfig(Section):
    max_iterations: int = Field(50, ge=1, le=1000, description="ICP iterations")
    max_correspondence_m: float = Field(1.0, gt=0.0, le=20.0, description="correspondences farther than this are ignored (m)")
    convergence_m: float = Field(1e-4, gt=0.0, description="stop when the update translation is below this (m)")
    voxel_size_m: float = Field(0.5, gt=0.01, le=5.0, description="points subsampled on this grid before ICP (m)")


class IcpGatesConfig(Section):
    min_overlap: float = Field(0.5, ge=0.0, le=1.0, description="fraction of query points with a neighbour within inlier_distance_m after ICP")
    max_rmse_m: float = Field(0.3, gt=0.0, le=10.0, description="RMSE of the inlier correspondences after ICP (m)")
    min_correspondences: int = Field(500, ge=3, description="inlier correspondences after ICP")
    inlier_distance_m: float = Field(0.5, gt=0.0, le=10.0, description="distance under which a correspondence is an inlier (m)")
    max_correction_m: float | None = Field(None, gt=0.0, description="reject when the loop implies a correction of the odometry larger than this (m); None = no check")


class SpectralGVConfig(Section):
    distance_m: float = Field(0.4, gt=0.0, le=10.0, description="pairwise length compatibility scale d (m)")
    num_points: int = Field(2000, ge=10, le=20000, description="keypoints subsampled uniformly per cloud")
    power_iterations: int = Field(5, ge=1, le=100, description="power iterations for the leading eigenvector")


class RansacConfig(Section):
    edge_ratio: float = Field(0.8, gt=0.0, lt=1.0, description="sampled triples with an edge length ratio below this are pruned")
    inlier_distance_m: float = Field(0.5, gt=0.0, le=10.0, description="inlier distance after alignment (m)")
    confidence: float = Field(0.999, gt=0.0, lt=1.0, description="early-stop confidence")
    max_iterations: int = Field(10000, ge=1, le=1_000_000, description="hypotheses at most")
    seed: int = Field(0, ge=0, description="random seed")


class SalsaGatesConfig(Section):
    min_sgv_score: float = Field(0.0, ge=0.0, description="minimum SpectralGV score")
    min_inliers: int = Field(30, ge=3, description="minimum RANSAC inliers")
    min_inlier_ratio: float = Field(0.1, ge=0.0, le=1.0, description="minimum RANSAC inlier ratio")
