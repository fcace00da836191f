"""Odometry noise per keyframe step and over longer stretches: what the pose graph's odometry sigmas stand for.

The odometry's relative pose over a stretch of reference path is compared with the reference's:
the error ``E = inv(dP) @ dQ`` (dP the odometry's motion, dQ the reference's, both
``inv(T_i) @ T_j`` of ``T_world_sensor`` poses) is what a GTSAM BetweenFactor whitens, in the
stretch's first sensor frame: rotation-vector components about the sensor's x, y, z (roll, pitch,
yaw for x forward, z up) in rad, then translation along x, y, z in m.

Over one keyframe step (``spacing_m``) the per-axis RMS is the white-noise sigma of one odometry
factor. A chain of N such factors spreads sqrt(N) times that; odometry whose error is systematic
(a slow tilt) drifts more over a long stretch, jittery odometry (errors that cancel at the next
step) less. ``OdometryNoise.random_walk_sigmas`` is the per-step sigma that matches the error over
``drift_length_m`` instead, and ``suggested_sigmas`` the larger of the two per axis.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from salsa_core.eval.trajectory import associate, path_pairs, relative_motions


@dataclass(frozen=True)
class Drive:
    """One drive's odometry and reference trajectory, on one clock.

    Attributes:
        reference_stamps, estimate_stamps: (N,), (M,) sorted stamps (s).
        reference_poses, estimate_poses: (N, 4, 4), (M, 4, 4) ``T_world_sensor``; the two world
            frames may differ (only relative motion is compared).
        name: for messages.
    """

    reference_stamps: np.ndarray
    reference_poses: np.ndarray
    estimate_stamps: np.ndarray
    estimate_poses: np.ndarray
    name: str = "drive"


@dataclass(frozen=True)
class AxisErrors:
    """Per-axis statistics of the odometry's error over stretches of ``length_m`` of reference path.

    Attributes:
        length_m: reference path per stretch (m).
        num_stretches: stretches measured (every drive pooled).
        rms: (6,) RMS per component: rotation x, y, z (rad), translation x, y, z (m).
        median_abs: (6,) median absolute error per component.
    """

    length_m: float
    num_stretches: int
    rms: np.ndarray
    median_abs: np.ndarray

    @classmethod
    def of(cls, errors: np.ndarray, length_m: float) -> AxisErrors:
        """Statistics of (K, 6) errors (``stretch_errors`` rows, any drives stacked), K >= 2."""
        errors = np.asarray(errors, dtype=np.float64).reshape(-1, 6)
        if errors.shape[0] < 2:
            raise ValueError(f"odometry noise over {length_m} m needs at least 2 stretches, got {errors.shape[0]}")
        return cls(float(length_m), int(errors.shape[0]), np.sqrt(np.mean(errors**2, axis=0)), np.median(np.abs(errors), axis=0))


@dataclass(frozen=True)
class OdometryNoise:
    """The odometry's error over one keyframe step and over a longer stretch.

    Attributes:
        step: over ``spacing_m`` (the keyframe spacing).
        drift: over ``drift_length_m``.
    """

    step: AxisErrors
    drift: AxisErrors

    @property
    def random_walk_sigmas(self) -> np.ndarray:
        """(6,) per-step sigmas whose white-noise chain spreads the measured drift over
        ``drift.length_m``: ``drift.rms / sqrt(drift.length_m / step.length_m)``."""
        return self.drift.rms / np.sqrt(self.drift.length_m / self.step.length_m)

    @property
    def suggested_sigmas(self) -> np.ndarray:
        """(6,) per axis the larger of the step RMS and the random-walk sigma: an odometry factor
        that claims no more precision than the odometry shows over one step or over the drift length."""
        return np.maximum(self.step.rms, self.random_walk_sigmas)


def stretch_errors(reference: np.ndarray, estimate: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """(K, 6) errors ``[rotation vector (rad), translation (m)]`` of ``inv(dP) @ dQ`` per pair.

    Args:
        reference, estimate: (N, 4, 4) associated ``T_world_sensor`` poses (one per stamp).
        pairs: (K, 2) int64 pose indices (i, j).
    """
    i, j = pairs[:, 0], pairs[:, 1]
    E = relative_motions(relative_motions(estimate[i], estimate[j]), relative_motions(reference[i], reference[j]))
    if not len(E):
        return np.zeros((0, 6))
    return np.hstack([Rotation.from_matrix(E[:, :3, :3]).as_rotvec(), E[:, :3, 3]])


@dataclass(frozen=True)
class _AssociatedDrive:
    """One drive's reference and odometry poses at the stamps that associate, (N, 4, 4) each."""

    reference: np.ndarray
    estimate: np.ndarray
    name: str
    max_time_diff_s: float

    @classmethod
    def of(cls, drive: Drive, max_time_diff_s: float) -> _AssociatedDrive:
        association = associate(drive.reference_stamps, drive.estimate_stamps, max_time_diff_s)
        return cls(
            np.asarray(drive.reference_poses, dtype=np.float64)[association.reference_indices],
            np.asarray(drive.estimate_poses, dtype=np.float64)[association.estimate_indices],
            drive.name,
            max_time_diff_s,
        )

    def errors(self, length_m: float) -> np.ndarray:
        """(K, 6) ``stretch_errors`` over consecutive stretches of ``length_m`` (see ``drive_errors``)."""
        if not length_m > 0.0:
            raise ValueError(f"the stretch length must be > 0 m, got {length_m}")
        pairs = path_pairs(self.reference[:, :3, 3], length_m) if self.reference.shape[0] else np.zeros((0, 2), dtype=np.int64)
        if pairs.shape[0] < 2:
            raise ValueError(
                f"{self.name}: only {pairs.shape[0]} stretches of {length_m} m fit in the {self.reference.shape[0]} poses that "
                f"associate within {self.max_time_diff_s} s; check that both trajectories share one clock and cover the same drive"
            )
        return stretch_errors(self.reference, self.estimate, pairs)


def drive_errors(drive: Drive, length_m: float, max_time_diff_s: float = 0.01) -> np.ndarray:
    """The (K, 6) errors of one drive's odometry over consecutive stretches of ``length_m``.

    Raises:
        ValueError: ``length_m`` is not positive, or fewer than 2 stretches fit in the associated
            poses (the message says how many associated).
    """
    return _AssociatedDrive.of(drive, max_time_diff_s).errors(length_m)


def measure_odometry_noise(
    drives: Sequence[Drive], spacing_m: float = 2.0, drift_length_m: float = 100.0, max_time_diff_s: float = 0.01
) -> OdometryNoise:
    """Pool every drive's odometry errors over ``spacing_m`` and over ``drift_length_m``.

    Args:
        drives: one or more drives.
        spacing_m: the keyframe spacing (``keyframes.min_distance_m``, m).
        drift_length_m: the longer stretch (m), about the path between two passes of a place.

    Raises:
        ValueError: no drive, ``drift_length_m`` not above ``spacing_m``, or a drive too short
            (see ``drive_errors``).
    """
    if not drives:
        raise ValueError("give at least one drive (odometry and reference trajectory)")
    if not drift_length_m > spacing_m:
        raise ValueError(f"the drift length ({drift_length_m} m) must be longer than the spacing ({spacing_m} m)")
    associated = [_AssociatedDrive.of(d, max_time_diff_s) for d in drives]
    step = np.concatenate([d.errors(spacing_m) for d in associated])
    drift = np.concatenate([d.errors(drift_length_m) for d in associated])
    return OdometryNoise(AxisErrors.of(step, spacing_m), AxisErrors.of(drift, drift_length_m))
