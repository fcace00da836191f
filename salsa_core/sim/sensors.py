"""LiDAR sensor models: where each firing of a sweep points and when it fires.

Sensor frame: x forward, y left, z up. Firing times are seconds from the start of the sweep,
in [0, period).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from salsa_core.sim.config import RosetteLidarConfig, SpinningLidarConfig


@dataclass(frozen=True)
class FiringPattern:
    """The rays of one sweep.

    Attributes:
        directions: (N, 3) float64 unit ray directions in the sensor frame.
        times: (N,) float64 firing time of each ray from the sweep start (s), non-decreasing.
        ring: (N,) int16 beam index (0 = top beam) for spinning sensors, -1 for others.
    """

    directions: np.ndarray
    times: np.ndarray
    ring: np.ndarray


def _unit(elevation: np.ndarray, azimuth: np.ndarray) -> np.ndarray:
    elevation, azimuth = np.broadcast_arrays(elevation, azimuth)
    ce = np.cos(elevation)
    return np.stack([ce * np.cos(azimuth), ce * np.sin(azimuth), np.sin(elevation)], axis=-1)


class _SensorModel:
    """What every sensor model shares: its validated config and the range limits read from it (m)."""

    config: SpinningLidarConfig | RosetteLidarConfig

    @property
    def min_range_m(self) -> float:
        return self.config.min_range_m

    @property
    def max_range_m(self) -> float:
        return self.config.max_range_m


class SpinningLidar(_SensorModel):
    """A rotating multi-beam sensor: ``columns`` firings per revolution, all beams of a column at once.

    The sweep starts at ``start_azimuth_deg`` and turns clockwise (seen from above) by default,
    like Velodyne and Ouster; the pattern is the same every sweep.
    """

    def __init__(self, config: SpinningLidarConfig):
        self.config = config
        if config.elevations_deg is not None:
            self.elevations_deg = np.asarray(config.elevations_deg, dtype=np.float64)
        else:
            self.elevations_deg = np.linspace(config.fov_up_deg, config.fov_down_deg, config.beams)
        self.period_s = 1.0 / config.rate_hz
        column = np.arange(config.columns)
        sense = -1.0 if config.clockwise else 1.0
        self.azimuths_rad = np.radians(config.start_azimuth_deg) + sense * 2.0 * np.pi * column / config.columns
        directions = _unit(np.radians(self.elevations_deg)[None, :], self.azimuths_rad[:, None])  # (C, B, 3)
        self._pattern = FiringPattern(
            directions=directions.reshape(-1, 3),
            times=np.repeat(column * self.period_s / config.columns, config.beams),
            ring=np.tile(np.arange(config.beams, dtype=np.int16), config.columns),
        )

    def pattern(self, sweep_start_s: float) -> FiringPattern:
        """The rays of the sweep starting at ``sweep_start_s`` (s; unused: the pattern repeats)."""
        return self._pattern


class RosetteLidar(_SensorModel):
    """A forward-looking scanner whose two counter-rotating prisms draw a rosette over a circular
    field of view; the pattern never repeats, so it depends on the sweep's start time.

    A firing at absolute time t points at the angular offset a(cos w1 t + cos w2 t, sin w1 t + sin w2 t)
    from the x axis (a = fov / 4), which fills the disc of radius fov / 2.
    """

    def __init__(self, config: RosetteLidarConfig):
        self.config = config
        self.period_s = 1.0 / config.rate_hz
        self._times = np.arange(config.points_per_scan) * self.period_s / config.points_per_scan

    def pattern(self, sweep_start_s: float) -> FiringPattern:
        """The rays of the sweep starting at ``sweep_start_s`` (s, since the sequence start)."""
        t = sweep_start_s + self._times
        a = np.radians(self.config.fov_deg) / 4.0
        w1, w2 = 2.0 * np.pi * self.config.prism_1_hz, 2.0 * np.pi * self.config.prism_2_hz
        u = a * (np.cos(w1 * t) + np.cos(w2 * t))
        v = a * (np.sin(w1 * t) + np.sin(w2 * t))
        off_axis = np.hypot(u, v)
        around = np.arctan2(v, u)
        directions = np.stack([np.cos(off_axis), np.sin(off_axis) * np.cos(around), np.sin(off_axis) * np.sin(around)], axis=1)
        return FiringPattern(directions=directions, times=self._times.copy(), ring=np.full(t.size, -1, dtype=np.int16))


Sensor = SpinningLidar | RosetteLidar


def make_sensor(config: SpinningLidarConfig | RosetteLidarConfig) -> Sensor:
    """The sensor model for a validated sensor config."""
    if isinstance(config, SpinningLidarConfig):
        return SpinningLidar(config)
    if isinstance(config, RosetteLidarConfig):
        return RosetteLidar(config)
    raise TypeError(f"no sensor model for {type(config).__name__}; pass a SpinningLidarConfig or RosetteLidarConfig")
