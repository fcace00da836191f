"""GTSAM pose-graph settings."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from salsa_core.config.base import Section


class PoseGraphConfig(Section):
    odom_sigma_rot_rad: float = Field(0.01, gt=0.0, description="odometry factor rotation sigma (rad)")
    odom_sigma_trans_m: float = Field(0.05, gt=0.0, description="odometry factor translation sigma (m)")
    loop_sigma_rot_rad: float = Field(0.02, gt=0.0, description="loop factor rotation sigma (rad)")
    loop_sigma_trans_m: float = Field(0.1, gt=0.0, description="loop factor translation sigma (m)")
    prior_sigma: float = Field(1e-6, gt=0.0, description="prior on the first keyframe (rad and m)")
    robust_kernel: Literal["cauchy", "huber", "gaussian"] = Field("cauchy", description="M-estimator of loop factors")
    robust_kernel_param: float = Field(1.0, gt=0.0, description="kernel parameter k (whitened units)")
    relinearize_threshold: float = Field(0.01, gt=0.0, description="iSAM2 relinearisation threshold")
    extra_iterations: int = Field(2, ge=0, le=100, description="extra iSAM2 updates after a loop is added")
