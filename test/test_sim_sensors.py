"""Sensor models (beam layout, field of view, timing) and rendering a sweep from a moving sensor."""

import numpy as np
import pytest

from salsa_core.config import ConfigError
from salsa_core.geometry import make_transform, yaw_matrix
from salsa_core.sim.config import SENSOR_PRESETS, NoiseConfig, RosetteLidarConfig, SpinningLidarConfig, sensor_preset, simulation_preset
from salsa_core.sim.scanner import render_scan
from salsa_core.sim.scene import Heightfield, SceneBuilder
from salsa_core.sim.sensors import RosetteLidar, SpinningLidar, make_sensor
from salsa_core.sim.trajectory import Trajectory

NO_NOISE = NoiseConfig(range_sigma_m=0.0, dropout_probability=0.0, intensity_sigma=0.0)


def _elevations_deg(pattern) -> np.ndarray:
    return np.degrees(np.arcsin(pattern.directions[:, 2]))


def test_hdl64_preset_has_64_beams_from_plus_2_to_minus_24_8_deg():
    sensor = make_sensor(sensor_preset("hdl64"))
    pattern = sensor.pattern(0.0)
    elevations = np.unique(np.round(_elevations_deg(pattern), 6))
    assert elevations.size == 64
    assert elevations.max() == pytest.approx(2.0) and elevations.min() == pytest.approx(-24.8)
    gaps = np.diff(np.sort(elevations))
    assert gaps[-31:].mean() == pytest.approx(1.0 / 3.0, abs=1e-3)  # dense upper block, sparser lower block
    assert gaps[:31].mean() > 0.45
    assert pattern.directions.shape == (64 * 1024, 3)
    np.testing.assert_allclose(np.linalg.norm(pattern.directions, axis=1), 1.0)


def test_uniform_wide_fov_preset_and_column_timing():
    sensor = make_sensor(sensor_preset("os1_128", columns=512))
    pattern = sensor.pattern(0.0)
    elevations = np.unique(np.round(_elevations_deg(pattern), 6))
    np.testing.assert_allclose(elevations, np.linspace(-22.5, 22.5, 128), atol=1e-6)
    assert np.all(np.diff(pattern.times) >= 0.0) and pattern.times.min() == 0.0
    assert pattern.times.max() == pytest.approx(0.1 * 511 / 512)
    first_column = np.degrees(np.arctan2(pattern.directions[:128, 1], pattern.directions[:128, 0]))
    second_column = np.degrees(np.arctan2(pattern.directions[128:256, 1], pattern.directions[128:256, 0]))
    np.testing.assert_allclose(np.abs(first_column), 180.0, atol=1e-6)  # starts behind
    np.testing.assert_allclose(np.mod(second_column - first_column, 360.0), 360.0 - 360.0 / 512, atol=1e-6)  # clockwise
    assert set(np.unique(pattern.ring)) == set(range(128))


def test_rosette_stays_inside_its_cone_fills_it_and_never_repeats():
    sensor = make_sensor(sensor_preset("livox_avia"))
    assert isinstance(sensor, RosetteLidar)
    first, later = sensor.pattern(0.0), sensor.pattern(0.1)
    assert 5000 <= first.directions.shape[0] <= 20000
    off_axis = np.degrees(np.arccos(np.clip(first.directions[:, 0], -1.0, 1.0)))
    assert off_axis.max() <= 70.4 / 2 + 1e-6 and off_axis.max() > 34.0
    y = first.directions[:, 1] / first.directions[:, 0]
    z = first.directions[:, 2] / first.directions[:, 0]
    cells = {(int(a), int(b)) for a, b in zip(np.floor(y / 0.1), np.floor(z / 0.1))}
    assert len(cells) > 0.6 * np.pi * (np.tan(np.radians(35.2)) / 0.1) ** 2  # most of the disc is covered
    assert not np.allclose(first.directions, later.directions)


def test_sensor_config_rejects_contradictions():
    with pytest.raises(ValueError, match="one elevation per beam"):
        SpinningLidarConfig(beams=4, elevations_deg=(1.0, 0.0, -1.0), fov_up_deg=1.0, fov_down_deg=-1.0)
    with pytest.raises(ValueError, match="disagree with elevations_deg"):
        SpinningLidarConfig(beams=2, elevations_deg=(2.0, -2.0), fov_up_deg=22.5, fov_down_deg=-22.5)
    with pytest.raises(ValueError, match="collapses"):
        RosetteLidarConfig(prism_1_hz=50.0, prism_2_hz=50.0)
    with pytest.raises(ConfigError, match="disagree"):
        simulation_preset("demo", {"sensor": {**SENSOR_PRESETS["hdl64"], "fov_up_deg": 22.5}})
    with pytest.raises(KeyError, match="hdl64"):
        sensor_preset("hdl46")


def _wall_scene():
    builder = SceneBuilder(Heightfield.flat(0.0))
    builder.add_box(np.array([30.0, 0.0, 5.0]), np.array([1.0, 200.0, 10.0]), 0.0, 0.5)  # face at x = 29.5
    return builder.build()


def _drive(speed_mps: float) -> Trajectory:
    times = np.array([0.0, 1.0])
    return Trajectory(times, np.stack([make_transform(translation=[speed_mps * t, 0.0, 1.5]) for t in times]))


def test_moving_sensor_returns_raw_points_at_each_firing_pose():
    scene = _wall_scene()
    sensor = SpinningLidar(SpinningLidarConfig(beams=16, columns=256, fov_up_deg=10.0, fov_down_deg=-10.0))
    speed = 10.0
    moving = render_scan(scene, sensor, _drive(speed), 0.0, NO_NOISE, np.random.default_rng(0), 0.0, "lidar")
    static = render_scan(scene, sensor, _drive(0.0), 0.0, NO_NOISE, np.random.default_rng(0), 0.0, "lidar")
    wall = (moving.points[:, 2] >= 0.0) & (moving.points[:, 0] > 0.0)  # above the horizon only the wall is hit
    assert wall.sum() > 500
    # raw convention: a wall point fired at time t lies at x = 29.5 - speed * t in the sensor frame at t
    np.testing.assert_allclose(moving.points[wall, 0], 29.5 - speed * moving.times[wall], atol=1e-6)
    assert moving.times.min() == 0.0 and moving.times.max() < 0.1
    first = moving.times == 0.0
    np.testing.assert_allclose(moving.points[first], static.points[static.times == 0.0])  # same pose at t = 0
    static_wall = (static.points[:, 2] >= 0.0) & (static.points[:, 0] > 0.0)
    np.testing.assert_allclose(static.points[static_wall, 0], 29.5, atol=1e-6)
    assert np.ptp(moving.points[wall, 0]) > 0.3  # skewed by the motion while the forward half of the sweep fires


def test_yawing_sensor_sees_the_wall_in_its_rotated_frame():
    scene = _wall_scene()
    sensor = SpinningLidar(SpinningLidarConfig(beams=1, columns=360, fov_up_deg=0.0, fov_down_deg=0.0))
    pose = make_transform(yaw_matrix(np.pi / 2), [0.0, 0.0, 1.5])  # facing +y: the wall is on the right
    cloud = render_scan(scene, sensor, Trajectory(np.array([0.0, 1.0]), np.stack([pose, pose])), 0.0, NO_NOISE, np.random.default_rng(0), 0.0, "lidar")
    right = np.argmin(np.abs(np.arctan2(cloud.points[:, 1], cloud.points[:, 0]) + np.pi / 2))
    np.testing.assert_allclose(cloud.points[right], [0.0, -29.5, 0.0], atol=1e-6)


def test_noise_dropouts_and_range_limits():
    scene = _wall_scene()
    sensor = SpinningLidar(SpinningLidarConfig(beams=16, columns=256, fov_up_deg=10.0, fov_down_deg=-10.0, min_range_m=9.0, max_range_m=40.0))
    clean = render_scan(scene, sensor, _drive(0.0), 0.0, NO_NOISE, np.random.default_rng(0), 5.0, "lidar")
    noisy = render_scan(scene, sensor, _drive(0.0), 0.0, NoiseConfig(range_sigma_m=0.05, dropout_probability=0.3), np.random.default_rng(0), 5.0, "lidar")
    ranges = np.linalg.norm(clean.points, axis=1)
    assert ranges.min() >= 9.0 and ranges.max() <= 40.0
    assert 0.6 < len(noisy) / len(clean) < 0.8
    assert clean.stamp == 5.0 and clean.frame_id == "lidar" and clean.intensity.dtype == np.float32
    assert np.all((clean.intensity >= 0.0) & (clean.intensity <= 1.0))
    wall = (noisy.points[:, 2] >= 0.0) & (noisy.points[:, 0] > 0.0)
    measured = np.linalg.norm(noisy.points[wall], axis=1)
    residual = measured - 29.5 / (noisy.points[wall, 0] / measured)  # measured minus true range along each ray
    assert abs(np.mean(residual)) < 0.01 and 0.04 < np.std(residual) < 0.06
