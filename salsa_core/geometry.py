"""Small SE(3) and point-cloud helpers shared by every stage.

Conventions (see salsa_core.types): a transform ``T_a_b`` is a (4, 4) float64 homogeneous matrix
mapping points in frame b into frame a (``p_a = R @ p_b + t``); rotations are (3, 3) float64;
angles are radians; points are (N, 3) arrays in metres.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

_ORTHONORMAL_TOLERANCE = 1e-5  # max |R^T R - I| entry accepted as a rotation (numerical noise)
_VOXEL_KEY_BITS = 21  # bits per axis when packing integer voxel coordinates into one int64


def make_transform(rotation: np.ndarray | None = None, translation: np.ndarray | None = None) -> np.ndarray:
    """Build a (4, 4) float64 transform from a (3, 3) rotation and a (3,) translation (m).

    Either part may be omitted: identity rotation / zero translation.
    """
    T = np.eye(4)
    if rotation is not None:
        rotation = np.asarray(rotation, dtype=np.float64)
        if rotation.shape != (3, 3):
            raise ValueError(f"rotation must have shape (3, 3), got {rotation.shape}")
        T[:3, :3] = rotation
    if translation is not None:
        translation = np.asarray(translation, dtype=np.float64).reshape(-1)
        if translation.shape != (3,):
            raise ValueError(f"translation must have 3 elements, got shape {translation.shape}")
        T[:3, 3] = translation
    return T


def invert_transform(T_a_b: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform, or of each of a (..., 4, 4) stack: returns ``T_b_a``
    (uses R^T, exact for rotations)."""
    T_a_b = np.asarray(T_a_b, dtype=np.float64)
    if T_a_b.shape[-2:] != (4, 4):
        raise ValueError(f"transforms must have shape (..., 4, 4), got {T_a_b.shape}")
    R_t = np.swapaxes(T_a_b[..., :3, :3], -1, -2)
    T_b_a = np.zeros_like(T_a_b)
    T_b_a[..., :3, :3] = R_t
    T_b_a[..., :3, 3] = -(R_t @ T_a_b[..., :3, 3:])[..., 0]
    T_b_a[..., 3, 3] = 1.0
    return T_b_a


def transform_points(T_a_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Map (N, 3) points from frame b into frame a; returns (N, 3) float64."""
    points_b = np.asarray(points_b, dtype=np.float64)
    if points_b.ndim != 2 or points_b.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points_b.shape}")
    T_a_b = np.asarray(T_a_b, dtype=np.float64)
    return points_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def yaw_matrix(yaw_rad: float) -> np.ndarray:
    """(3, 3) float64 rotation by ``yaw_rad`` about +z (counter-clockwise seen from above)."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_angle(T_or_R: np.ndarray) -> float:
    """Heading (rad, in [-pi, pi]: atan2 gives -pi for R10 = -0.0) of a (3, 3) rotation or (4, 4) transform: atan2(R10, R00)."""
    R = np.asarray(T_or_R, dtype=np.float64)[:3, :3]
    return float(np.arctan2(R[1, 0], R[0, 0]))


def rotation_angle(T_or_R: np.ndarray) -> float:
    """Angle (rad, in [0, pi]) of the rotation part of a (3, 3) rotation or (4, 4) transform."""
    R = np.asarray(T_or_R, dtype=np.float64)[:3, :3]
    cos_angle = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.arccos(cos_angle))


def _numbers(text: str, count: int, form: str) -> list[float]:
    """The ``count`` comma-separated finite numbers of ``text``; ValueError naming ``form`` otherwise."""
    try:
        values = [float(value) for value in text.split(",")]
    except ValueError:
        values = []
    if len(values) != count or not np.all(np.isfinite(values)):
        raise ValueError(f"{text!r} is not a pose: give {count} comma-separated numbers {form}")
    return values


def planar_pose(text: str) -> np.ndarray:
    """(4, 4) float64 pose from ``"x,y,z,yaw_deg"`` (m, m, m, and deg about the z axis), as an
    operator gives a start pose.

    Raises:
        ValueError: not four comma-separated finite numbers (the message shows the form).
    """
    x, y, z, yaw_deg = _numbers(text, 4, "x,y,z,yaw_deg (m, m, m, deg), e.g. 12.5,-3,0,90")
    return make_transform(yaw_matrix(np.radians(yaw_deg)), [x, y, z])


def mounting_pose(text: str) -> np.ndarray:
    """(4, 4) float64 pose from ``"x,y,z,roll_deg,pitch_deg,yaw_deg"`` (m and deg; fixed-axis roll,
    pitch, yaw as in URDF: R = Rz(yaw) Ry(pitch) Rx(roll)), as a sensor's mounting is given.

    Raises:
        ValueError: not six comma-separated finite numbers (the message shows the form).
    """
    x, y, z, roll, pitch, yaw = _numbers(text, 6, "x,y,z,roll_deg,pitch_deg,yaw_deg (m, m, m, deg, deg, deg), e.g. 0.2,0,1.8,0,0,90")
    return make_transform(Rotation.from_euler("xyz", [roll, pitch, yaw], degrees=True).as_matrix(), [x, y, z])


def orthonormality_error(R: np.ndarray) -> float:
    """The largest entry of ``|R^T R - I|`` of a (3, 3) block: 0 for an exact rotation or reflection."""
    R = np.asarray(R, dtype=np.float64)
    return float(np.abs(R.T @ R - np.eye(3)).max())


def as_transform(T: np.ndarray, name: str = "transform") -> np.ndarray:
    """Validate a rigid transform and return it as a new (4, 4) float64 array.

    Raises:
        ValueError: wrong shape, non-finite entries, a last row other than [0, 0, 0, 1], or a
            rotation block that is not orthonormal with determinant +1 (``name`` is in the message).
    """
    T = np.array(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a (4, 4) homogeneous matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name} has non-finite entries: {T.tolist()}")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=_ORTHONORMAL_TOLERANCE):
        raise ValueError(f"{name} last row must be [0, 0, 0, 1], got {T[3].tolist()}")
    R = T[:3, :3]
    if orthonormality_error(R) > _ORTHONORMAL_TOLERANCE or np.linalg.det(R) < 0.0:
        raise ValueError(f"{name} rotation block is not a proper rotation (R^T R != I or det < 0); re-orthonormalise it")
    return T


def voxel_downsample_indices(points: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """Indices of the first point (in input order) falling in each occupied voxel.

    Args:
        points: (N, 3) float array, metres, any frame.
        voxel_size_m: edge of the cubic voxel grid anchored at the frame origin (m).

    Returns:
        (M,) int64 indices into ``points``, ascending; M <= N. Deterministic.

    Raises:
        ValueError: bad shape, non-positive voxel size, non-finite points, or a cloud too large
            for the packed voxel keys (more than 2^20 voxels from the origin along an axis).
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {points.shape}")
    if not voxel_size_m > 0.0:
        raise ValueError(f"voxel_size_m must be > 0, got {voxel_size_m}")
    if points.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    if not np.all(np.isfinite(points)):
        raise ValueError("points contain NaN or inf; drop non-finite points before downsampling")
    keys = np.floor(points / voxel_size_m).astype(np.int64)
    half_range = 1 << (_VOXEL_KEY_BITS - 1)
    if keys.min() < -half_range or keys.max() >= half_range:
        raise ValueError(
            f"points span more than {half_range} voxels of {voxel_size_m} m from the origin; "
            "use a larger voxel size or points closer to the origin"
        )
    keys += half_range
    packed = (keys[:, 0] << (2 * _VOXEL_KEY_BITS)) | (keys[:, 1] << _VOXEL_KEY_BITS) | keys[:, 2]
    _, first = np.unique(packed, return_index=True)
    return np.sort(first).astype(np.int64)


def voxel_downsample(points: np.ndarray, voxel_size_m: float) -> np.ndarray:
    """Keep the first point of each occupied voxel (original coordinates, input order).

    Args:
        points: (N, 3) float array, metres.
        voxel_size_m: voxel edge (m).

    Returns:
        (M, 3) array of the same dtype as ``points``.
    """
    points = np.asarray(points)
    return points[voxel_downsample_indices(points, voxel_size_m)]
