"""Trajectory files: TUM and KITTI round trips, quaternion conversion, malformed lines."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from salsa_core.geometry import as_transform
from salsa_core.io.trajectory import (
    StampedPose,
    TrajectoryError,
    pose_arrays,
    pose_from_xyzquat,
    pose_to_xyzquat,
    poses_to_xyzquat,
    read_kitti_poses,
    read_times,
    read_tum,
    write_kitti_poses,
    write_tum,
)


def _poses(n: int = 20, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    poses[:, :3, 3] = rng.uniform(-500, 500, size=(n, 3))
    return poses


def test_xyzquat_conversion_is_inverse_and_qw_non_negative():
    for pose in _poses():
        vector = pose_to_xyzquat(pose)
        assert vector.shape == (7,) and vector[6] >= 0
        np.testing.assert_allclose(pose_from_xyzquat(vector), pose, atol=1e-12)


def test_a_stack_converts_as_each_pose_alone():
    poses = _poses(50, seed=3)
    poses[::2, :3, :3] = poses[::2, :3, :3] @ Rotation.from_euler("z", 179.0, degrees=True).as_matrix()  # qw near 0 either side
    rows = poses_to_xyzquat(poses)
    assert rows.shape == (50, 7) and np.all(rows[:, 6] >= 0)
    for pose, row in zip(poses, rows):
        np.testing.assert_allclose(pose_from_xyzquat(row), pose, atol=1e-12)
        quat = Rotation.from_matrix(pose[:3, :3]).as_quat()
        np.testing.assert_allclose(row[3:], quat if quat[3] >= 0 else -quat, atol=1e-15)
    assert poses_to_xyzquat(np.zeros((0, 4, 4))).shape == (0, 7)
    with pytest.raises(TrajectoryError, match=r"\(N, 4, 4\)"):
        poses_to_xyzquat(np.eye(4))


def test_quaternion_order_is_xyzw():
    half = np.sqrt(0.5)
    pose = pose_from_xyzquat([1, 2, 3, 0, 0, half, half])  # +90 deg about z
    np.testing.assert_allclose(pose[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_array_equal(pose[:3, 3], [1, 2, 3])


def test_tum_round_trip(tmp_path):
    poses = [StampedPose(1_700_000_000.0 + 0.1 * i, T) for i, T in enumerate(_poses())]
    path = write_tum(tmp_path / "sub" / "traj.tum", poses)
    first = path.read_text().splitlines()[0].split()
    assert len(first) == 8
    loaded = read_tum(path)
    assert len(loaded) == len(poses)
    for original, back in zip(poses, loaded):
        assert back.stamp == original.stamp
        np.testing.assert_allclose(back.T_parent_child, original.T_parent_child, atol=1e-9)


def test_tum_of_numpy_stamps_reads_back(tmp_path):
    stamps = 1_700_000_000.0 + 0.1 * np.arange(3)  # np.float64 items, whose repr is np.float64(...)
    path = write_tum(tmp_path / "traj.tum", [StampedPose(t, T) for t, T in zip(stamps, _poses())])
    assert [pose.stamp for pose in read_tum(path)] == stamps.tolist()


def test_pose_arrays_keep_the_order_and_shapes():
    matrices = _poses(3)
    arrays = pose_arrays([StampedPose(t, T) for t, T in zip([2.0, 0.5, 1.0], matrices)])
    assert arrays.stamps.tolist() == [2.0, 0.5, 1.0] and arrays.stamps.dtype == np.float64
    np.testing.assert_array_equal(arrays.poses, matrices)
    empty = pose_arrays([])
    assert empty.stamps.shape == (0,) and empty.poses.shape == (0, 4, 4)


def test_tum_skips_comments_and_blank_lines(tmp_path):
    path = tmp_path / "t.tum"
    path.write_text("# timestamp tx ty tz qx qy qz qw\n\n1.0 1 2 3 0 0 0 1\n  \n2.0 4 5 6 0 0 0 2\n")
    loaded = read_tum(path)
    assert [p.stamp for p in loaded] == [1.0, 2.0]
    np.testing.assert_allclose(loaded[1].T_parent_child[:3, :3], np.eye(3))  # quaternion normalised
    np.testing.assert_array_equal(loaded[1].T_parent_child[:3, 3], [4, 5, 6])


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("1 0 0 0 0 0 0 1\n2 0 0 0 0 0 1\n", r":2: 7 numbers, a TUM line has 8"),
        ("1 0 0 0 0 0 0 1\n\n2 0 0 x 0 0 0 1\n", r":3: not all numbers"),
        ("1 0 0 0 0 0 0 0\n", r":1: quaternion .* is not a finite non-zero rotation"),
        ("1 0 0 0 0 0 0 1\nnan 0 0 0 0 0 0 1\n", r":2: a non-finite number in 'nan 0 0 0 0 0 0 1'"),
        ("1 0 nan 0 0 0 0 1\n", r":1: a non-finite number in '1 0 nan 0 0 0 0 1'"),
    ],
)
def test_malformed_tum_lines_name_the_line(tmp_path, text, expected):
    path = tmp_path / "bad.tum"
    path.write_text(text)
    with pytest.raises(TrajectoryError, match=expected):
        read_tum(path)


def test_kitti_round_trip(tmp_path):
    poses = _poses()
    path = write_kitti_poses(tmp_path / "poses.txt", poses)
    assert all(len(line.split()) == 12 for line in path.read_text().splitlines())
    loaded = read_kitti_poses(path)
    assert loaded.shape == (20, 4, 4)
    np.testing.assert_array_equal(loaded, poses)


@pytest.mark.parametrize(("reader", "text"), [(read_kitti_poses, "1 0 0 0 0 1 0 0 0 0 1 inf\n"), (read_times, "0.1\nnan\n")])
def test_non_finite_kitti_poses_and_times_are_refused(tmp_path, reader, text):
    path = tmp_path / "bad.txt"
    path.write_text(text)
    with pytest.raises(TrajectoryError, match=r"bad.txt:\d: a non-finite number in"):
        reader(path)


def test_kitti_malformed_line(tmp_path):
    path = tmp_path / "poses.txt"
    path.write_text(" ".join(["1"] * 12) + "\n" + " ".join(["1"] * 11) + "\n")
    with pytest.raises(TrajectoryError, match=r"poses.txt:2: 11 numbers, a KITTI pose line has 12"):
        read_kitti_poses(path)


def test_kitti_rotations_written_with_few_digits_become_rotations_and_others_are_refused(tmp_path):
    poses = _poses()
    path = tmp_path / "rounded.txt"
    path.write_text("".join(" ".join(f"{v:.4g}" for v in pose[:3, :].reshape(-1)) + "\n" for pose in poses))
    loaded = read_kitti_poses(path)
    for pose in loaded:
        as_transform(pose)  # the pipeline's rigid-transform check (1e-5)
    np.testing.assert_allclose(loaded[:, :3, :3], poses[:, :3, :3], atol=2e-3)
    np.testing.assert_allclose(loaded[:, :3, 3], poses[:, :3, 3], rtol=1e-3)
    for name, rotation in (("scaled", 1.1 * np.eye(3)), ("reflection", np.diag([1.0, 1.0, -1.0]))):
        bad = tmp_path / f"{name}.txt"
        bad.write_text(" ".join(["1 0 0 0 0 1 0 0 0 0 1 0"]) + "\n" + " ".join(str(v) for v in np.c_[rotation, np.zeros(3)].reshape(-1)) + "\n")
        with pytest.raises(TrajectoryError, match=rf"{name}.txt:2: the first 3 columns are not a rotation"):
            read_kitti_poses(bad)


def test_writing_a_wrong_shape_is_refused(tmp_path):
    with pytest.raises(TrajectoryError, match=r"\(4, 4\)"):
        write_kitti_poses(tmp_path / "p.txt", [np.eye(3)])
    with pytest.raises(TrajectoryError, match=r"\(4, 4\)"):
        write_tum(tmp_path / "p.tum", [StampedPose(0.0, np.eye(4)), StampedPose(1.0, np.eye(3))])


def test_read_times(tmp_path):
    path = tmp_path / "times.txt"
    path.write_text("0.0\n1.036e-01\n2.0E-1\n")
    np.testing.assert_allclose(read_times(path), [0.0, 0.1036, 0.2])


def test_missing_file_raises_file_not_found(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.tum"):
        read_tum(tmp_path / "nope.tum")


def test_shared_trajectories_load(shared_data):
    kitti = read_kitti_poses(shared_data / "kitti00" / "poses.txt")
    assert kitti.shape == (4541, 4, 4)
    np.testing.assert_allclose(kitti[0], np.eye(4), atol=1e-6)
    assert 3000 < np.linalg.norm(np.diff(kitti[:, :3, 3], axis=0), axis=1).sum() < 4500  # ~3.7 km route
    hku = read_kitti_poses(shared_data / "hku2" / "optimized_poses.txt")
    times = read_times(shared_data / "hku2" / "times.txt")
    assert hku.shape == (266, 4, 4) and times.shape == (266,)
    assert np.all(np.diff(times) > 0)


@pytest.mark.parametrize("kind", ["tum", "kitti"])
def test_a_trajectory_write_that_fails_leaves_the_previous_file_whole(tmp_path, monkeypatch, kind):
    import salsa_core.io.atomic_write as atomic_write

    def write(path, poses):
        if kind == "tum":
            return write_tum(path, [StampedPose(float(i), T) for i, T in enumerate(poses)])
        return write_kitti_poses(path, poses)

    path = tmp_path / f"trajectory.{kind}"
    write(path, [np.eye(4)] * 3)
    before = path.read_bytes()

    def disk_full(_):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(atomic_write.os, "fsync", disk_full)
    with pytest.raises(OSError, match="No space left"):
        write(path, [np.eye(4)] * 5)
    assert path.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == [path.name]
