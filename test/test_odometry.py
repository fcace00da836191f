"""KissOdometry on a ray-cast synthetic room: trajectory accuracy, deskewing, input guards."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from salsa_core.config.odometry import OdometryConfig
from salsa_core.geometry import invert_transform, make_transform, rotation_angle
from salsa_core.odometry import KissOdometry, OdometryError

ROOM_LO = np.array([-15.0, -10.0, 0.0])  # ground at z = 0, walls around, open sky (no ceiling)
ROOM_HI = np.array([15.0, 10.0, np.inf])
SWEEP_S = 0.1  # one revolution per frame, 10 Hz
AZIMUTHS = 720
ELEVATIONS_DEG = np.linspace(-15.0, 15.0, 64)


def sensor_pose(t: float) -> np.ndarray:
    """T_world_sensor at time t (s): starts at rest, reaches ~4 m/s after 1 s on a gentle curve,
    with yaw and a little roll/pitch."""
    u = t * t / 2.0 if t < 1.0 else t - 0.5  # path parameter: speed ramps from 0 to 1 in 1 s
    position = [-8.0 + 4.0 * u, 2.0 * np.sin(0.4 * u), 1.5 + 0.05 * np.sin(u)]
    rpy = [0.01 * np.sin(2.0 * u), 0.015 * np.cos(1.5 * u), 0.3 * np.sin(0.5 * u)]
    return make_transform(Rotation.from_euler("xyz", rpy).as_matrix(), position)


def make_boxes(count: int, seed: int = 42) -> list[tuple[np.ndarray, np.ndarray]]:
    """``count`` axis-aligned (lo, hi) boxes standing on the ground, at least 2.5 m from the path."""
    rng = np.random.default_rng(seed)
    path_xy = np.array([sensor_pose(t)[:2, 3] for t in np.linspace(-0.5, 4.5, 60)])
    boxes = []
    while len(boxes) < count:
        centre, half, height = rng.uniform([-14, -9], [14, 9]), rng.uniform(0.4, 1.5, 2), rng.uniform(0.8, 4.0)
        if np.min(np.linalg.norm(path_xy - centre, axis=1)) > 2.5:
            boxes.append((np.array([*(centre - half), 0.0]), np.array([*(centre + half), height])))
    return boxes


BOXES = make_boxes(20)


def ray_ranges(origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """(R,) distance along each unit ray (world frame) to the first surface; inf for open sky."""
    with np.errstate(divide="ignore", invalid="ignore"):
        wall = np.where(directions > 0, ROOM_HI, ROOM_LO)
        ranges = np.nanmin(np.where(directions != 0, (wall - origins) / directions, np.inf), axis=1)
        for lo, hi in BOXES:
            t1, t2 = (lo - origins) / directions, (hi - origins) / directions
            t_near = np.nanmax(np.minimum(t1, t2), axis=1)
            t_far = np.nanmin(np.maximum(t1, t2), axis=1)
            hit = (t_near <= t_far) & (t_near > 0)
            ranges = np.where(hit, np.minimum(ranges, t_near), ranges)
    return ranges


def sweep(t_start: float, moving: bool, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """One spinning-LiDAR sweep starting at t_start: (N, 3) sensor-frame points and (N,) times (s).

    With ``moving`` each azimuth column is cast from the pose at its own time (a skewed sweep);
    otherwise the whole sweep is cast from the pose at the end of the sweep.
    """
    az = np.linspace(0.0, 2 * np.pi, AZIMUTHS, endpoint=False)
    el = np.deg2rad(ELEVATIONS_DEG)
    az_grid, el_grid = np.meshgrid(az, el, indexing="ij")  # (A, E)
    dirs_s = np.stack([np.cos(el_grid) * np.cos(az_grid), np.cos(el_grid) * np.sin(az_grid), np.sin(el_grid)], -1)
    col_times = az / (2 * np.pi) * SWEEP_S
    poses = np.stack([sensor_pose(t_start + (t if moving else col_times[-1])) for t in col_times])  # (A, 4, 4)
    origins = np.broadcast_to(poses[:, None, :3, 3], dirs_s.shape).reshape(-1, 3)
    dirs_w = np.einsum("aij,aej->aei", poses[:, :3, :3], dirs_s).reshape(-1, 3)
    ranges = ray_ranges(origins, dirs_w) + rng.normal(0.0, 0.01, len(origins))
    times = np.repeat(col_times, len(el))
    hit = np.isfinite(ranges)
    return dirs_s.reshape(-1, 3)[hit] * ranges[hit, None], times[hit]


def run_sequence(odometry: KissOdometry, frames: int, moving: bool, use_times: bool):
    """Register ``frames`` sweeps; returns estimated and true T_odom_sensor lists (pose at sweep end)."""
    rng = np.random.default_rng(0)
    T_w_s0 = sensor_pose(SWEEP_S * (1 - 1 / AZIMUTHS))
    estimates, truths = [], []
    for k in range(frames):
        t0 = k * SWEEP_S
        points, times = sweep(t0, moving, rng)
        result = odometry.register(points, times if use_times else None)
        estimates.append(result.T_odom_sensor)
        truths.append(invert_transform(T_w_s0) @ sensor_pose(t0 + SWEEP_S * (1 - 1 / AZIMUTHS)))
    return estimates, truths


def errors(estimates, truths) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame translation (m) and rotation (deg) errors of the estimated poses."""
    deltas = [invert_transform(t) @ e for e, t in zip(estimates, truths)]
    return (np.array([np.linalg.norm(d[:3, 3]) for d in deltas]),
            np.array([np.rad2deg(rotation_angle(d)) for d in deltas]))


def rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(values**2)))


@pytest.fixture
def config() -> OdometryConfig:
    return OdometryConfig(voxel_size_m=0.5, min_range_m=0.5, max_range_m=60.0)


def test_trajectory_in_static_sweeps_is_accurate(config):
    odometry = KissOdometry(config)
    estimates, truths = run_sequence(odometry, frames=25, moving=False, use_times=False)
    trans_err, rot_err = errors(estimates, truths)
    assert np.linalg.norm(truths[-1][:3, 3]) > 6.0  # the sensor really moved
    assert rms(trans_err) < 0.05 and trans_err.max() < 0.12, f"translation errors (m) {trans_err.round(3)}"
    assert rms(rot_err) < 0.2 and rot_err.max() < 0.3, f"rotation errors (deg) {rot_err.round(3)}"
    assert odometry.num_frames == 25


def test_deskewing_compensates_motion_within_the_sweep(config):
    deskewed, truths = run_sequence(KissOdometry(config), frames=25, moving=True, use_times=True)
    trans_err, rot_err = errors(deskewed, truths)
    assert rms(trans_err) < 0.07 and trans_err.max() < 0.2, f"translation errors (m) {trans_err.round(3)}"
    assert rms(rot_err) < 0.25 and rot_err.max() < 0.5, f"rotation errors (deg) {rot_err.round(3)}"
    skewed, _ = run_sequence(KissOdometry(config), frames=25, moving=True, use_times=False)
    assert rms(errors(skewed, truths)[0]) > 2.0 * rms(trans_err)


def test_result_exposes_deskewed_points_and_time_offset(config):
    odometry = KissOdometry(config)
    rng = np.random.default_rng(1)
    for k in range(3):  # at full speed: the third frame is deskewed with the motion of the second
        points, times = sweep(2.0 + k * SWEEP_S, moving=True, rng=rng)
        result = odometry.register(points, times)
    assert result.deskewed
    assert result.time_offset_s == pytest.approx(SWEEP_S * (1 - 1 / AZIMUTHS))
    assert result.points.shape[1] == 3 and result.points.dtype == np.float64
    ranges = np.linalg.norm(result.points, axis=1)
    assert ranges.min() > config.min_range_m and ranges.max() < config.max_range_m
    assert result.num_points == len(result.points) <= result.num_input_points == len(points)
    assert 0 < result.num_registration_points < result.num_points
    # deskewing moved the early columns (they were cast up to one sweep before the pose time)
    assert not np.allclose(result.points, points[: len(result.points)])


@pytest.mark.parametrize("bad", ["zeros", "constant", "nan", "inf"])
def test_unusable_times_disable_deskew_without_crashing(config, bad, caplog):
    odometry = KissOdometry(config)
    rng = np.random.default_rng(2)
    caplog.set_level(logging.WARNING, logger="salsa_core.odometry")
    results = []
    for k in range(3):
        points, times = sweep(k * SWEEP_S, moving=False, rng=rng)
        times = {"zeros": np.zeros_like(times), "constant": np.full_like(times, 7.0)}.get(bad, times)
        if bad in ("nan", "inf"):
            times[5] = np.nan if bad == "nan" else np.inf
        results.append(odometry.register(points, times))
    assert not any(r.deskewed for r in results)
    assert all(r.time_offset_s == 0.0 for r in results)
    assert np.all(np.isfinite(results[-1].T_odom_sensor))
    assert sum("deskewing disabled" in r.message for r in caplog.records) == 1  # throttled


def test_empty_and_too_small_frames_raise_and_keep_state(config):
    odometry = KissOdometry(config)
    rng = np.random.default_rng(3)
    odometry.register(*sweep(0.0, moving=False, rng=rng))
    before = odometry.T_odom_sensor
    with pytest.raises(OdometryError, match="min_points"):
        odometry.register(np.zeros((0, 3)))
    with pytest.raises(OdometryError, match="min_points"):
        odometry.register(np.full((500, 3), 0.1))  # all inside min_range
    with pytest.raises(OdometryError, match="min_points"):
        odometry.register(np.full((500, 3), np.nan))
    with pytest.raises(OdometryError, match=r"shape \(N, 3\)"):
        odometry.register(np.zeros((10, 4)))
    with pytest.raises(OdometryError, match="one time per point"):
        odometry.register(np.ones((200, 3)) * 5, np.zeros(3))
    assert odometry.num_frames == 1
    np.testing.assert_array_equal(odometry.T_odom_sensor, before)


def test_non_finite_points_are_dropped_with_their_times(config):
    rng = np.random.default_rng(4)
    clean = [sweep(k * SWEEP_S, moving=True, rng=rng) for k in range(3)]
    odometry, reference = KissOdometry(config), KissOdometry(config)
    for points, times in clean:
        dirty = points.copy()
        dirty[::50] = np.nan
        dirty[1::50, 2] = -np.inf
        dirty[2::50, 0] = 1e300  # its squared range overflows
        keep = np.ones(len(points), bool)
        keep[::50] = keep[1::50] = keep[2::50] = False
        result = odometry.register(dirty, times)
        expected = reference.register(points[keep], times[keep])
        assert np.all(np.isfinite(result.points)) and result.num_input_points == len(points)
        np.testing.assert_allclose(result.T_odom_sensor, expected.T_odom_sensor, atol=1e-9)  # TBB sums in any order
        np.testing.assert_allclose(result.points, expected.points, atol=1e-9)


def test_reset_starts_a_new_odometry_frame(config):
    odometry = KissOdometry(config)
    rng = np.random.default_rng(5)
    for k in range(3):
        odometry.register(*sweep(2.0 + k * SWEEP_S, moving=False, rng=rng))
    assert np.linalg.norm(odometry.T_odom_sensor[:3, 3]) > 0.5
    odometry.reset()
    assert odometry.num_frames == 0
    result = odometry.register(*sweep(10 * SWEEP_S, moving=False, rng=rng))
    np.testing.assert_allclose(result.T_odom_sensor, np.eye(4))


def test_config_fields_reach_kiss_icp():
    config = OdometryConfig(voxel_size_m=0.7, min_range_m=2.0, max_range_m=50.0, max_points_per_voxel=7,
                            deskew=False, max_num_iterations=42, convergence_criterion=0.002,
                            initial_threshold_m=1.5, min_motion_th_m=0.2, fixed_threshold_m=0.9)
    kiss = KissOdometry(config)._kiss.config
    assert kiss.mapping.voxel_size == 0.7 and kiss.mapping.max_points_per_voxel == 7
    assert (kiss.data.min_range, kiss.data.max_range, kiss.data.deskew) == (2.0, 50.0, False)
    assert kiss.registration.max_num_iterations == 42 and kiss.registration.convergence_criterion == 0.002
    assert kiss.adaptive_threshold.initial_threshold == 1.5 and kiss.adaptive_threshold.min_motion_th == 0.2
    assert kiss.adaptive_threshold.fixed_threshold == 0.9


@pytest.mark.parametrize("first", [94, 198])
def test_real_kitti_frame_pair_matches_ground_truth(shared_data, first):
    from salsa_core.io.kitti import read_kitti_bin
    from salsa_core.io.trajectory import read_kitti_poses
    from salsa_core.sim.trajectory import KITTI_T_CAM_VELO

    poses = read_kitti_poses(shared_data / "kitti00" / "poses.txt")  # T_cam0_cam
    odometry = KissOdometry(OdometryConfig())
    for frame in (first, first + 1):
        result = odometry.register(read_kitti_bin(shared_data / "kitti00" / "velodyne" / f"{frame:06d}.bin").points)
    truth = invert_transform(KITTI_T_CAM_VELO) @ invert_transform(poses[first]) @ poses[first + 1] @ KITTI_T_CAM_VELO
    error = invert_transform(truth) @ result.T_odom_sensor
    assert np.linalg.norm(truth[:3, 3]) > 0.3  # the car moved
    assert np.linalg.norm(error[:3, 3]) < 0.1 and np.rad2deg(rotation_angle(error)) < 0.5
