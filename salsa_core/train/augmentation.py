"""Random perturbations of training clouds, so the model is robust where SALSA claims it is.

Each cloud independently loses a random fraction of its points and, with some chance, one
azimuth sector (occlusion), gets small Gaussian noise, then a random yaw and sensor-height
change. The rigid part is returned as ``T_augmented_sensor`` so that correspondences between
augmented clouds can still be computed from the poses. Rows that are exactly (0, 0, 0) (no-return
points, which preprocessing removes) are dropped first: noise and the height change would
otherwise move them off zero, and they would survive preprocessing as a voxel at the sensor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from salsa_core.config.train import AugmentConfig
from salsa_core.geometry import make_transform, transform_points, yaw_matrix


@dataclass(frozen=True)
class AugmentedCloud:
    """An augmented training cloud.

    Attributes:
        points: (M, 3) float32 points in metres, augmented sensor frame.
        T_augmented_sensor: (4, 4) float64 maps original sensor-frame points into the augmented
            frame (the random yaw and height change; identity when augmentation is off).
    """

    points: np.ndarray
    T_augmented_sensor: np.ndarray


def sector_mask(points: np.ndarray, start_deg: float, width_deg: float) -> np.ndarray:
    """(N,) bool: True for points whose azimuth atan2(y, x) lies in [start, start + width) (deg, mod 360)."""
    azimuth = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
    return np.mod(azimuth - start_deg, 360.0) < width_deg


def augment_cloud(points: np.ndarray, config: AugmentConfig, rng: np.random.Generator) -> AugmentedCloud:
    """Apply dropout, sector occlusion, noise, yaw and height jitter drawn from ``rng``.

    Args:
        points: (N, 3) float x, y, z in metres, sensor frame; all-zero rows are dropped (when
            enabled) before anything is drawn.
        config: the ranges of each perturbation.
        rng: the source of every random draw (seeded by the caller for reproducible runs).
    """
    points = np.asarray(points, dtype=np.float64)[:, :3]
    if not config.enabled:
        return AugmentedCloud(points.astype(np.float32), np.eye(4))
    points = points[(points != 0.0).any(axis=1)]
    keep = rng.random(points.shape[0]) >= rng.uniform(0.0, config.max_dropout)
    if rng.random() < config.occlusion_probability:
        keep &= ~sector_mask(points, rng.uniform(0.0, 360.0), rng.uniform(0.0, config.max_occlusion_deg))
    points = points[keep]
    if config.noise_sigma_m > 0.0:
        points = points + rng.normal(0.0, config.noise_sigma_m, size=points.shape)
    yaw = np.radians(rng.uniform(-config.max_yaw_deg, config.max_yaw_deg))
    height = rng.uniform(-config.max_height_jitter_m, config.max_height_jitter_m)
    T_augmented_sensor = make_transform(yaw_matrix(yaw), np.array([0.0, 0.0, -height]))
    return AugmentedCloud(transform_points(T_augmented_sensor, points).astype(np.float32), T_augmented_sensor)
