"""GTSAM pose-graph settings. Sigmas are per axis; rotation sigmas apply to each rotation-vector axis."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from salsa_core.config.base import Section


class PoseGraphConfig(Section):
    odom_sigma_rot_rad: float = Field(0.01, gt=0.0, description="odometry factor rotation sigma between consecutive keyframes (rad)")
    odom_sigma_trans_m: float = Field(0.05, gt=0.0, description="odometry factor translation sigma between consecutive keyframes (m)")
    loop_sigma_rot_rad: float = Field(0.02, gt=0.0, description="loop factor rotation sigma when add_loop gets no sigmas or information (rad)")
    loop_sigma_trans_m: float = Field(0.1, gt=0.0, description="loop factor translation sigma when add_loop gets no sigmas or information (m)")
    prior_sigma: float = Field(1e-6, gt=0.0, description="prior on the first keyframe of the graph, which fixes the map frame (rad and m)")
    session_prior_sigma_rot_rad: float = Field(10.0, gt=0.0, description="weak prior on the first keyframe of every later session until loops tie it to the map (rad)")
    session_prior_sigma_trans_m: float = Field(1000.0, gt=0.0, description="weak prior on the first keyframe of every later session (m)")
    robust_kernel: Literal["cauchy", "huber", "gaussian"] = Field("cauchy", description="M-estimator of loop factors (gaussian = none)")
    robust_kernel_param: float = Field(3.0, gt=0.0, description="kernel parameter k on the whitened loop residual (sigma units)")
    relinearize_threshold: float = Field(0.01, gt=0.0, description="iSAM2 relinearises a variable whose update exceeds this (rad and m, tangent space)")
    relinearize_skip: int = Field(1, ge=1, le=100, description="iSAM2 checks relinearisation every N updates")
    extra_iterations: int = Field(2, ge=0, le=100, description="extra iSAM2 updates run by optimize() (after loops are added or removed)")
