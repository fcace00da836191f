"""Render one LiDAR sweep of a moving sensor: every ray is cast from the sensor pose at its own
firing time, and the returned points stay raw (not deskewed).

Convention of the returned cloud: point i is ``range_i * direction_i`` in the sensor frame AT ITS
FIRING TIME (what a real driver publishes, and what KISS-ICP's deskewing expects); ``times`` are
seconds from the sweep's first firing; the stamp is chosen by the caller.
"""

from __future__ import annotations

import numpy as np

from salsa_core.sim.config import NoiseConfig
from salsa_core.sim.raycast import RayHits, cast_rays
from salsa_core.sim.scene import Scene
from salsa_core.sim.sensors import FiringPattern, Sensor
from salsa_core.sim.trajectory import Trajectory
from salsa_core.types import PointCloud


def cast_sweep(scene: Scene, pattern: FiringPattern, trajectory: Trajectory, sweep_start_s: float, max_range_m: float) -> RayHits:
    """Noise-free hits of every ray of ``pattern`` fired from ``trajectory`` starting at ``sweep_start_s`` (s)."""
    unique_times, ray_time = np.unique(pattern.times, return_inverse=True)
    poses = trajectory.pose_at(sweep_start_s + unique_times)  # (U, 4, 4) T_world_sensor
    rotations = poses[ray_time, :3, :3]
    directions = np.einsum("nij,nj->ni", rotations, pattern.directions)
    return cast_rays(scene, poses[ray_time, :3, 3], directions, max_range_m)


def render_scan(
    scene: Scene,
    sensor: Sensor,
    trajectory: Trajectory,
    sweep_start_s: float,
    noise: NoiseConfig,
    rng: np.random.Generator,
    stamp: float,
    frame_id: str,
    pattern_time_s: float | None = None,
) -> PointCloud:
    """One sweep as the sensor would report it.

    Args:
        scene: the world.
        sensor: the sensor model.
        trajectory: T_world_sensor over time; the sweep runs from ``sweep_start_s`` for one period.
        sweep_start_s: time of the first firing (s, trajectory clock).
        noise: range noise, dropouts and intensity noise.
        rng: draws the noise (seed it per scan for reproducible random access).
        stamp: header stamp given to the cloud (s).
        frame_id: sensor frame name.
        pattern_time_s: time that sets a non-repetitive pattern's phase (s); defaults to ``sweep_start_s``.

    Returns:
        PointCloud with (N, 3) float64 raw points (sensor frame at each point's firing time),
        (N,) float64 times from the sweep start (s), (N,) float32 intensity in [0, 1], ordered by
        firing time; rays without a return are left out.
    """
    pattern = sensor.pattern(sweep_start_s if pattern_time_s is None else pattern_time_s)
    hits = cast_sweep(scene, pattern, trajectory, sweep_start_s, sensor.max_range_m)
    n = hits.range_m.size
    measured = hits.range_m + rng.normal(0.0, noise.range_sigma_m, n) if noise.range_sigma_m > 0.0 else hits.range_m
    keep = (
        np.isfinite(hits.range_m)
        & (hits.cos_incidence >= noise.min_cos_incidence)
        & (rng.random(n) >= noise.dropout_probability)
        & (measured >= sensor.min_range_m)
        & (measured <= sensor.max_range_m)
    )
    intensity = hits.reflectivity * (0.25 + 0.75 * hits.cos_incidence) + rng.normal(0.0, noise.intensity_sigma, n)
    return PointCloud(
        points=measured[keep, None] * pattern.directions[keep],
        stamp=float(stamp),
        frame_id=frame_id,
        times=pattern.times[keep].astype(np.float64),
        intensity=np.clip(intensity[keep], 0.0, 1.0).astype(np.float32),
    )
