"""GTSAM pose-graph settings. Sigmas are per axis of the GTSAM tangent space (rotation vector, then
translation, in the keyframe's sensor frame); the loop and prior sigmas apply to every axis alike.

The odometry defaults are what `salsa odometry-noise` suggests for KISS-ICP on the simulated training
worlds 11 and 12 (16 x 1024 beams, 7-10 m/s, keyframes 2 m apart): per axis the larger of the RMS
error over one keyframe step and the random-walk sigma of the error over 100 m (README, "Odometry
sigmas"). Before 2026-12-18 they were 0.01 rad and 0.05 m on every axis."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from salsa_core.config.base import Section


ODOM_SIGMA_FIELDS = (
    "odom_sigma_rot_x_rad", "odom_sigma_rot_y_rad", "odom_sigma_rot_z_rad",
    "odom_sigma_trans_x_m", "odom_sigma_trans_y_m", "odom_sigma_trans_z_m",
)
"""The odometry sigma fields in GTSAM tangent order (rotation x, y, z, then translation x, y, z)."""


class PoseGraphConfig(Section):
    odom_sigma_rot_x_rad: float = Field(0.0053, gt=0.0, description="odometry factor sigma between consecutive keyframes: rotation about the keyframe's sensor x axis (rad; roll for x forward)")
    odom_sigma_rot_y_rad: float = Field(0.005, gt=0.0, description="odometry factor sigma: rotation about the sensor y axis (rad; pitch for y left)")
    odom_sigma_rot_z_rad: float = Field(0.0055, gt=0.0, description="odometry factor sigma: rotation about the sensor z axis (rad; yaw for z up)")
    odom_sigma_trans_x_m: float = Field(0.11, gt=0.0, description="odometry factor sigma: translation along the keyframe's sensor x axis (m; forward)")
    odom_sigma_trans_y_m: float = Field(0.059, gt=0.0, description="odometry factor sigma: translation along the sensor y axis (m)")
    odom_sigma_trans_z_m: float = Field(0.26, gt=0.0, description="odometry factor sigma: translation along the sensor z axis (m)")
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

    @property
    def odom_sigmas(self) -> tuple[float, float, float, float, float, float]:
        """The odometry factor's sigmas in GTSAM tangent order: rotation x, y, z (rad), then translation x, y, z (m)."""
        return tuple(getattr(self, name) for name in ODOM_SIGMA_FIELDS)
