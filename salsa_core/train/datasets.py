"""Training data: any sequence of LiDAR scans with a pose per scan, behind one interface.

A :class:`ScanSequence` gives scans (sensor frame) and ``T_world_sensor`` poses. Sequences that
share a ``place`` share one world frame (two drives through the same simulated world, or a
KITTI sequence with itself), so positives can be found across them; frames of different places
are always negatives. :class:`TrainingSet` concatenates sequences under one frame index.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from salsa_core.geometry import as_transform
from salsa_core.io.kitti import KittiSequence, read_kitti_bin
from salsa_core.io.pcd import read_pcd
from salsa_core.io.trajectory import read_kitti_poses, read_times
from salsa_core.scan_window import merge_into_frame
from salsa_core.types import PointCloud


class DatasetError(ValueError):
    """A training sequence is malformed (no poses, mismatched lengths, stamps out of range)."""


class ScanSequence(ABC):
    """A sequence of scans with a pose per scan.

    Attributes:
        name: unique name of the sequence (used in logs and checkpoint metadata).
        place: sequences with the same place share one world frame.
        stamps: (N,) float64 scan stamps in seconds, non-decreasing.
        poses: (N, 4, 4) float64 ``T_world_sensor`` of each scan (world = the place's frame).
    """

    def __init__(self, name: str, place: str, stamps: np.ndarray, poses: np.ndarray) -> None:
        stamps = np.asarray(stamps, dtype=np.float64).reshape(-1)
        poses = np.asarray(poses, dtype=np.float64)
        if poses.ndim != 3 or poses.shape[1:] != (4, 4):
            raise DatasetError(f"sequence {name!r}: poses must be (N, 4, 4) T_world_sensor, got shape {poses.shape}")
        if poses.shape[0] != stamps.shape[0]:
            raise DatasetError(f"sequence {name!r}: {poses.shape[0]} poses but {stamps.shape[0]} stamps; give one pose per scan")
        for index, pose in enumerate(poses):
            as_transform(pose, f"sequence {name!r} pose {index}")
        self.name = name
        self.place = place
        self.stamps = stamps
        self.poses = poses

    def __len__(self) -> int:
        return int(self.stamps.shape[0])

    @abstractmethod
    def load(self, index: int) -> np.ndarray:
        """(M, 3) float32 x, y, z of scan ``index`` in metres, sensor frame."""


class ArraySequence(ScanSequence):
    """Scans held in memory (simulated drives, clouds read from a bag, test fixtures).

    Args:
        name: sequence name.
        place: world-frame identity (see :class:`ScanSequence`).
        clouds: N arrays (M_i, >=3) x, y, z in metres, sensor frame (extra columns dropped).
        poses: (N, 4, 4) T_world_sensor.
        stamps: (N,) seconds.
    """

    def __init__(self, name: str, place: str, clouds: Sequence[np.ndarray], poses: np.ndarray, stamps: np.ndarray) -> None:
        super().__init__(name, place, stamps, poses)
        if len(clouds) != len(self):
            raise DatasetError(f"sequence {name!r}: {len(clouds)} clouds but {len(self)} poses")
        self._clouds = [np.ascontiguousarray(np.asarray(c)[:, :3], dtype=np.float32) for c in clouds]

    @classmethod
    def from_pointclouds(cls, name: str, place: str, clouds: Sequence[PointCloud], poses: np.ndarray) -> ArraySequence:
        """Build from PointClouds; their header stamps become the sequence stamps."""
        return cls(name, place, [c.points for c in clouds], poses, np.array([c.stamp for c in clouds]))

    def load(self, index: int) -> np.ndarray:
        return self._clouds[index]


class MergedScanSequence(ScanSequence):
    """Every ``step``-th scan of ``base``, each merged with the scans just before it.

    Scan ``i`` of this sequence is base scan ``i * step`` together with the ``scans - 1`` base
    scans before it (fewer at the start), mapped through the base's poses into its own sensor
    frame: the cloud the pipeline describes with ``keyframes.accumulate_scans`` = ``scans``.

    Args:
        base: the sequence of single scans, with a pose per scan.
        scans: how many consecutive base scans make one cloud (>= 1).
        step: keep every step-th base scan (>= 1).
    """

    def __init__(self, base: ScanSequence, scans: int, step: int = 1) -> None:
        if scans < 1 or step < 1:
            raise DatasetError(f"scans and step must be >= 1, got scans={scans}, step={step}")
        self._base = base
        self._scans = scans
        self._targets = np.arange(0, len(base), step)
        name = base.name if scans == 1 else f"{base.name}_merged{scans}"
        super().__init__(name, base.place, base.stamps[self._targets], base.poses[self._targets])

    def load(self, index: int) -> np.ndarray:
        target = int(self._targets[index])
        first = max(0, target - self._scans + 1)
        clouds = [self._base.load(j) for j in range(first, target + 1)]
        return merge_into_frame(self._base.poses[target], clouds, self._base.poses[first : target + 1]).astype(np.float32)


class KittiScanSequence(ScanSequence):
    """A KITTI-format folder (velodyne/*.bin + poses.txt + calib.txt), scans read on demand.

    Args:
        root: the sequence folder.
        T_cam_velo: (4, 4) calibration when the folder has no calib.txt.
        name: sequence name; default the folder name.
        place: default the sequence name (a KITTI sequence is its own world frame).

    Raises:
        DatasetError: the folder gives no LiDAR poses (no poses.txt, or no calibration).
    """

    def __init__(self, root: str | Path, T_cam_velo: np.ndarray | None = None, name: str | None = None, place: str | None = None):
        kitti = KittiSequence(root, T_cam_velo=T_cam_velo)
        missing = [file for file, table in (("poses.txt", kitti.camera_poses), ("calib.txt", kitti.T_cam_velo)) if table is None]
        if missing:
            raise DatasetError(
                f"{root} has no {' and no '.join(missing)}: a KITTI-format folder gives each scan a LiDAR pose from poses.txt "
                "(the left camera's ground truth) and the Tr line of calib.txt (camera <- velodyne); "
                f"put the sequence's {' and '.join(missing)} into the folder (KITTI odometry: calib.txt in data_odometry_calib.zip, "
                "poses.txt in data_odometry_poses.zip)"
            )
        name = name or Path(root).name
        indices = [int(p.stem) for p in kitti.scan_paths]
        poses = [kitti.lidar_pose(i) for i in indices]
        super().__init__(name, place or name, np.array([kitti.stamp(i) for i in indices]), np.stack(poses))
        self._paths = kitti.scan_paths

    def load(self, index: int) -> np.ndarray:
        return read_kitti_bin(self._paths[index]).points.astype(np.float32)


class PcdFolderSequence(ScanSequence):
    """A keyframe folder: ``Scans/*.pcd`` (sensor frame), a KITTI-format pose file (one 3x4
    ``T_world_sensor`` line per scan, in file-name order: by number when every name is one, so
    that ``10.pcd`` follows ``9.pcd``) and ``times.txt`` (one stamp per scan),
    as SLAM tools such as FAST-LIO + Scan Context save them (../shared/data/hku2).

    Args:
        root: the folder.
        poses: pose file name inside ``root``.
        name: sequence name; default the folder name.
        place: default the sequence name.

    Raises:
        DatasetError: no scans, or the pose or time counts differ from the scan count.
        FileNotFoundError: the pose or time file is missing.
    """

    def __init__(self, root: str | Path, poses: str = "optimized_poses.txt", name: str | None = None, place: str | None = None):
        root = Path(root)
        self._paths = sorted((root / "Scans").glob("*.pcd"))
        if all(path.stem.isdigit() for path in self._paths):
            self._paths.sort(key=lambda path: int(path.stem))
        if not self._paths:
            raise DatasetError(f"{root}/Scans holds no .pcd file")
        pose_array = read_kitti_poses(root / poses)
        stamps = read_times(root / "times.txt")
        if not len(pose_array) == len(stamps) == len(self._paths):
            raise DatasetError(f"{root}: {len(self._paths)} scans, {len(pose_array)} poses in {poses} and {len(stamps)} times; give one of each per scan")
        name = name or root.name
        super().__init__(name, place or name, stamps, pose_array)

    @staticmethod
    def is_folder(path: str | Path) -> bool:
        """True when ``path`` looks like a keyframe folder (a Scans/ directory and times.txt)."""
        path = Path(path)
        return (path / "Scans").is_dir() and (path / "times.txt").is_file()

    def load(self, index: int) -> np.ndarray:
        return read_pcd(self._paths[index]).points[:, :3].astype(np.float32)


def interpolate_poses(reference_stamps: np.ndarray, reference_poses: np.ndarray, stamps: np.ndarray) -> np.ndarray:
    """Poses at ``stamps`` by linear translation and slerp rotation between reference poses.

    Args:
        reference_stamps: (K,) float64 increasing seconds.
        reference_poses: (K, 4, 4) float64 T_world_sensor.
        stamps: (M,) seconds, each within [reference_stamps[0], reference_stamps[-1]].

    Returns:
        (M, 4, 4) float64 T_world_sensor.

    Raises:
        DatasetError: fewer than 2 reference poses, non-increasing reference stamps, or a
            stamp outside the reference time range.
    """
    reference_stamps = np.asarray(reference_stamps, dtype=np.float64)
    stamps = np.asarray(stamps, dtype=np.float64)
    if reference_stamps.shape[0] < 2 or np.any(np.diff(reference_stamps) <= 0):
        raise DatasetError("the reference trajectory needs at least 2 poses with strictly increasing stamps")
    outside = (stamps < reference_stamps[0]) | (stamps > reference_stamps[-1])
    if outside.any():
        raise DatasetError(
            f"{int(outside.sum())} scan stamps lie outside the reference trajectory "
            f"[{reference_stamps[0]:.3f}, {reference_stamps[-1]:.3f}] s; trim the scans or extend the reference"
        )
    rotations = Slerp(reference_stamps, Rotation.from_matrix(reference_poses[:, :3, :3]))(stamps)
    poses = np.tile(np.eye(4), (stamps.shape[0], 1, 1))
    poses[:, :3, :3] = rotations.as_matrix()
    for axis in range(3):
        poses[:, axis, 3] = np.interp(stamps, reference_stamps, reference_poses[:, axis, 3])
    return poses


class TrainingSet:
    """Sequences concatenated under one frame index ``0 .. len - 1``.

    Attributes:
        sequences: the sequences, in order.
        positions: (N, 3) float64 sensor position of every frame in its place's world frame (m).
        places: (N,) int64 place id of every frame (equal ids share a world frame).
        stamps: (N,) float64 seconds.
        sequence_of: (N,) int64 sequence index of every frame.
    """

    def __init__(self, sequences: Sequence[ScanSequence]) -> None:
        if not sequences:
            raise DatasetError("a training set needs at least one sequence")
        names = [s.name for s in sequences]
        if len(set(names)) != len(names):
            raise DatasetError(f"sequence names must be unique, got {names}")
        empty = [s.name for s in sequences if len(s) == 0]
        if empty:
            raise DatasetError(f"sequences without scans: {empty}")
        self.sequences = list(sequences)
        place_names = sorted({s.place for s in sequences})
        place_id = {p: i for i, p in enumerate(place_names)}
        self.place_names = place_names
        self.sequence_of = np.concatenate([np.full(len(s), i, dtype=np.int64) for i, s in enumerate(sequences)])
        self._local = np.concatenate([np.arange(len(s), dtype=np.int64) for s in sequences])
        self.poses = np.concatenate([s.poses for s in sequences])
        self.positions = self.poses[:, :3, 3].copy()
        self.places = np.concatenate([np.full(len(s), place_id[s.place], dtype=np.int64) for s in sequences])
        self.stamps = np.concatenate([s.stamps for s in sequences])

    def __len__(self) -> int:
        return int(self.positions.shape[0])

    def load(self, index: int) -> np.ndarray:
        """(M, 3) float32 points of frame ``index`` in metres, sensor frame."""
        return self.sequences[int(self.sequence_of[index])].load(int(self._local[index]))

    def describe(self) -> list[dict[str, object]]:
        """One entry per sequence (name, place, scans): the data recipe for checkpoint metadata."""
        return [{"name": s.name, "place": s.place, "scans": len(s)} for s in self.sequences]
