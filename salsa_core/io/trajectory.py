"""Trajectory files: TUM (``t x y z qx qy qz qw``), KITTI (row-major 3x4 per line) and time lists.

Every pose is a (4, 4) float64 ``T_parent_child`` mapping child-frame points into the parent
frame (e.g. ``T_world_sensor``). Quaternions are (qx, qy, qz, qw), Hamilton, unit norm.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from salsa_core.geometry import orthonormality_error
from salsa_core.io.atomic_write import write_atomically

logger = logging.getLogger(__name__)

_ROUNDED_ROTATION = 1e-9  # max |R^T R - I| entry of a KITTI rotation kept as written; above it, re-orthonormalised
_MAX_ROTATION_ERROR = 1e-2  # above this |R^T R - I| entry a KITTI rotation block is refused, not a rounded rotation


class TrajectoryError(ValueError):
    """A trajectory file or pose is malformed; the message names the file and line."""


@dataclass(frozen=True)
class StampedPose:
    """A pose at a time.

    Attributes:
        stamp: seconds.
        T_parent_child: (4, 4) float64 pose mapping child-frame points into the parent frame.
    """

    stamp: float
    T_parent_child: np.ndarray


@dataclass(frozen=True)
class PoseArrays:
    """A trajectory as arrays.

    Attributes:
        stamps: (N,) float64 seconds.
        poses: (N, 4, 4) float64 ``T_parent_child``, row k at ``stamps[k]``.
    """

    stamps: np.ndarray
    poses: np.ndarray


def pose_arrays(poses: Sequence[StampedPose]) -> PoseArrays:
    """The stamps and poses of ``poses`` as arrays, in the given order (N may be 0)."""
    stamps = np.array([float(pose.stamp) for pose in poses], dtype=np.float64)
    matrices = np.array([pose.T_parent_child for pose in poses], dtype=np.float64).reshape(-1, 4, 4)
    return PoseArrays(stamps, matrices)


def pose_from_xyzquat(xyzquat: np.ndarray) -> np.ndarray:
    """(7,) ``x y z qx qy qz qw`` (metres, unit quaternion) -> (4, 4) float64 pose.

    The quaternion is normalised; a zero quaternion raises TrajectoryError.
    """
    values = np.asarray(xyzquat, dtype=np.float64).reshape(-1)
    if values.shape != (7,):
        raise TrajectoryError(f"expected 7 numbers x y z qx qy qz qw, got {values.size}")
    if not np.all(np.isfinite(values)) or np.linalg.norm(values[3:]) < 1e-12:
        raise TrajectoryError(f"quaternion {values[3:].tolist()} is not a finite non-zero rotation")
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_quat(values[3:]).as_matrix()
    pose[:3, 3] = values[:3]
    return pose


def pose_to_xyzquat(pose: np.ndarray) -> np.ndarray:
    """(4, 4) pose -> (7,) float64 ``x y z qx qy qz qw`` with qw >= 0."""
    return poses_to_xyzquat(_checked_pose(pose)[None])[0]


def poses_to_xyzquat(poses: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses -> (N, 7) float64 ``x y z qx qy qz qw`` rows with qw >= 0, in one
    rotation conversion (a single one costs about 0.1 ms, most of it per call)."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise TrajectoryError(f"poses must be an (N, 4, 4) stack, got shape {poses.shape}")
    if not len(poses):
        return np.zeros((0, 7))
    quats = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    quats[quats[:, 3] < 0] *= -1.0
    return np.hstack([poses[:, :3, 3], quats])


def _checked_pose(pose: np.ndarray) -> np.ndarray:
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4):
        raise TrajectoryError(f"a pose must be a (4, 4) matrix, got shape {pose.shape}")
    return pose


def _rows(path: str | Path, width: int, what: str) -> list[tuple[int, np.ndarray]]:
    """(line number, (width,) float64 finite) for every non-empty, non-# line of ``path``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} file {path} not found")
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        try:
            values = np.array([float(token) for token in text.split()], dtype=np.float64)
        except ValueError:
            raise TrajectoryError(f"{path}:{number}: not all numbers in {text!r}; a {what} line has {width} numbers") from None
        if values.size != width:
            raise TrajectoryError(f"{path}:{number}: {values.size} numbers, a {what} line has {width}")
        if not np.all(np.isfinite(values)):
            raise TrajectoryError(f"{path}:{number}: a non-finite number in {text!r}; drop the line or fix its source")
        rows.append((number, values))
    return rows


def _format(values: np.ndarray) -> str:
    return " ".join(repr(float(v)) for v in values)


def read_tum(path: str | Path) -> list[StampedPose]:
    """Read a TUM trajectory: one ``t x y z qx qy qz qw`` per line (s, m); ``#`` lines skipped."""
    poses = []
    for number, values in _rows(path, 8, "TUM"):
        try:
            pose = pose_from_xyzquat(values[1:])
        except TrajectoryError as error:
            raise TrajectoryError(f"{path}:{number}: {error}") from None
        poses.append(StampedPose(stamp=float(values[0]), T_parent_child=pose))
    logger.debug("read %d TUM poses from %s", len(poses), path)
    return poses


def write_tum(path: str | Path, poses: Sequence[StampedPose]) -> Path:
    """Write ``poses`` as a TUM trajectory (full float precision), replacing the file whole or not
    at all; returns the path."""
    path = Path(path)
    rows = poses_to_xyzquat(np.array([_checked_pose(pose.T_parent_child) for pose in poses]).reshape(-1, 4, 4))
    lines = [f"{float(pose.stamp)!r} {_format(row)}" for pose, row in zip(poses, rows)]
    write_atomically(path, ["".join(line + "\n" for line in lines).encode()])
    return path


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """Read a KITTI pose file: 12 numbers per line, the top 3x4 of each pose, row-major.

    A rotation block written with few digits (its ``R^T R`` off the identity by more than 1e-9
    and at most 1e-2 in any entry) is replaced by the nearest rotation, so that poses printed
    with 4 or 5 significant digits pass the pipeline's rigid-transform checks (1e-5).

    Returns:
        (N, 4, 4) float64 poses, line k -> pose k.

    Raises:
        TrajectoryError: a malformed line, or a rotation block that is no rounded rotation
            (``R^T R`` off the identity by more than 1e-2, or a reflection); the message names the line.
    """
    rows = _rows(path, 12, "KITTI pose")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    rounded = 0
    for index, (number, values) in enumerate(rows):
        poses[index, :3, :] = values.reshape(3, 4)
        R = poses[index, :3, :3]
        error = orthonormality_error(R)
        if error > _MAX_ROTATION_ERROR or np.linalg.det(R) <= 0.0:
            raise TrajectoryError(
                f"{path}:{number}: the first 3 columns are not a rotation (R^T R off the identity by {error:.2g}, "
                f"det {np.linalg.det(R):.3g}); a KITTI pose line is the top 3x4 of a rigid transform, row-major"
            )
        if error > _ROUNDED_ROTATION:
            U, _, Vt = np.linalg.svd(R)
            poses[index, :3, :3] = U @ Vt
            rounded += 1
    if rounded:
        logger.debug("%s: %d of %d rotation blocks re-orthonormalised (their digits left R^T R off the identity)", path, rounded, len(rows))
    return poses


def write_kitti_poses(path: str | Path, poses: np.ndarray | Sequence[np.ndarray]) -> Path:
    """Write (N, 4, 4) poses as a KITTI pose file (top 3x4 row-major per line), replacing the file
    whole or not at all; returns the path."""
    path = Path(path)
    lines = [_format(_checked_pose(pose)[:3, :].reshape(-1)) for pose in poses]
    write_atomically(path, ["".join(line + "\n" for line in lines).encode()])
    return path


def read_times(path: str | Path) -> np.ndarray:
    """Read one timestamp (s) per line, as in KITTI ``times.txt``; returns (N,) float64."""
    return np.array([values[0] for _, values in _rows(path, 1, "times")], dtype=np.float64)
