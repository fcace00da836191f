"""Typed configuration of the synthetic LiDAR world: world, route, sensor, noise, presets.

Every length is in metres, angle in degrees, time in seconds, speed in m/s, unless the field
name says otherwise. ``SimulationConfig`` is the single object ``simulate_sequence`` needs.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from salsa_core.config.base import Section
from salsa_core.config.io import deep_merge, validate_config


def _check_range(low: float, high: float, name: str) -> None:
    if low > high:
        raise ValueError(f"{name}: minimum {low} is larger than maximum {high}; swap them or widen the range")


class CityConfig(Section):
    """A procedural city: a grid of blocks separated by roads, buildings along the block edges."""

    blocks_x: int = Field(4, ge=1, le=30, description="blocks along world x")
    blocks_y: int = Field(4, ge=1, le=30, description="blocks along world y")
    scenery_ring: bool = Field(True, description="surround the drivable blocks with one ring of blocks that no route enters")
    block_min_m: float = Field(60.0, ge=20.0, le=500.0, description="smallest block side, kerb to kerb (m)")
    block_max_m: float = Field(100.0, ge=20.0, le=500.0, description="largest block side, kerb to kerb (m)")
    road_width_m: float = Field(14.0, ge=6.0, le=60.0, description="road width kerb to kerb (m)")
    sidewalk_width_m: float = Field(4.0, ge=0.0, le=20.0, description="sidewalk between kerb and building line (m)")
    kerb_height_m: float = Field(0.15, ge=0.0, le=0.5, description="sidewalk height above the road; 0 = no kerbs (m)")
    setback_max_m: float = Field(3.0, ge=0.0, le=30.0, description="buildings stand up to this far behind the building line (m)")
    lot_width_min_m: float = Field(12.0, ge=4.0, le=200.0, description="narrowest building lot along the street (m)")
    lot_width_max_m: float = Field(35.0, ge=4.0, le=200.0, description="widest building lot along the street (m)")
    building_depth_min_m: float = Field(10.0, ge=3.0, le=100.0, description="shallowest building, street to back (m)")
    building_depth_max_m: float = Field(22.0, ge=3.0, le=100.0, description="deepest building, street to back (m)")
    building_height_min_m: float = Field(6.0, ge=2.0, le=300.0, description="lowest building (m)")
    building_height_max_m: float = Field(32.0, ge=2.0, le=300.0, description="highest building (m)")
    floor_height_m: float = Field(3.2, ge=2.0, le=6.0, description="storey height; sets ledges and balconies (m)")
    empty_lot_probability: float = Field(0.15, ge=0.0, le=1.0, description="chance a lot holds a wall and trees instead of a building")
    park_block_probability: float = Field(0.1, ge=0.0, le=1.0, description="chance a whole block is a park (trees, benches, low walls)")
    courtyard_building_probability: float = Field(0.5, ge=0.0, le=1.0, description="chance of a yawed free-standing building inside a block")
    tree_spacing_m: float = Field(10.0, ge=2.0, le=100.0, description="spacing of street-tree slots along a sidewalk (m)")
    tree_probability: float = Field(0.75, ge=0.0, le=1.0, description="chance a street-tree slot holds a tree (on tree-lined streets)")
    tree_lined_probability: float = Field(0.7, ge=0.0, le=1.0, description="chance a block side is tree-lined")
    light_spacing_m: float = Field(30.0, ge=5.0, le=200.0, description="street-light spacing (m)")
    parking_slot_m: float = Field(6.5, ge=4.5, le=20.0, description="length of a kerbside parking slot (m)")
    parked_car_probability: float = Field(0.65, ge=0.0, le=1.0, description="chance a parking slot holds a car")
    clutter_per_100m: float = Field(8.0, ge=0.0, le=50.0, description="bins, benches, bollards, hydrants per 100 m of sidewalk")
    ground_relief_m: float = Field(1.5, ge=0.0, le=50.0, description="amplitude of the gentle terrain undulation (m)")
    ground_wavelength_m: float = Field(350.0, ge=50.0, le=10000.0, description="shortest terrain undulation wavelength (m)")
    ground_tilt: float = Field(0.01, ge=0.0, le=0.1, description="largest overall ground slope (rise per run, m/m)")
    ground_cell_m: float = Field(4.0, ge=0.5, le=50.0, description="heightfield grid cell (m)")

    @model_validator(mode="after")
    def _ranges(self) -> CityConfig:
        _check_range(self.block_min_m, self.block_max_m, "block_min_m/block_max_m")
        _check_range(self.lot_width_min_m, self.lot_width_max_m, "lot_width_min_m/lot_width_max_m")
        _check_range(self.building_depth_min_m, self.building_depth_max_m, "building_depth_min_m/building_depth_max_m")
        _check_range(self.building_height_min_m, self.building_height_max_m, "building_height_min_m/building_height_max_m")
        return self


class CorridorConfig(Section):
    """A straight indoor corridor of identical bays: doors, pillars and lamps at a fixed spacing."""

    length_m: float = Field(60.0, ge=10.0, le=1000.0, description="corridor length between its end walls (m)")
    width_m: float = Field(3.0, ge=1.5, le=20.0, description="wall to wall (m)")
    height_m: float = Field(3.0, ge=2.0, le=20.0, description="floor to ceiling (m)")
    bay_spacing_m: float = Field(6.0, ge=2.0, le=50.0, description="length of one repeated bay (m)")
    door_width_m: float = Field(1.0, ge=0.5, le=5.0, description="door opening width (m)")
    door_height_m: float = Field(2.1, ge=1.5, le=5.0, description="door opening height (m)")
    door_recess_m: float = Field(0.25, ge=0.02, le=2.0, description="door leaf set back behind the wall face (m)")
    pillar_depth_m: float = Field(0.3, ge=0.0, le=1.0, description="pillar protrusion from the wall at every bay boundary; 0 = none (m)")
    pillar_width_m: float = Field(0.4, ge=0.05, le=2.0, description="pillar width along the corridor (m)")
    route_passes: int = Field(3, ge=2, le=20, description="straight passes: out, back, out, ... (U-turns at the ends)")
    end_margin_m: float = Field(4.0, ge=0.5, le=50.0, description="U-turns happen this far from the end walls (m)")
    lane_offset_m: float = Field(0.4, ge=0.0, le=5.0, description="path offset to the right of the centre line (m)")
    speed_mps: float = Field(1.2, gt=0.0, le=5.0, description="walking / robot cruise speed (m/s)")


class PoseFileConfig(Section):
    """Drive along a recorded route (e.g. KITTI ground truth) with a city built around it."""

    path: str | None = Field(None, description="pose file; required when world = 'pose_file'")
    format: Literal["kitti_camera", "kitti_lidar"] = Field(
        "kitti_camera",
        description="kitti_camera: KITTI 3x4 left-camera poses, converted with KITTI T_cam_velo; kitti_lidar: 3x4 poses of the sensor itself",
    )
    start_index: int = Field(0, ge=0, description="first pose line used (0-based)")
    stop_index: int | None = Field(None, ge=1, description="pose lines from start_index up to (excluding) this; None = to the end")
    step: int = Field(1, ge=1, le=1000, description="render a scan at every step-th pose")
    period_s: float = Field(0.1, gt=0.0, le=10.0, description="time between consecutive pose lines (s)")
    street_half_width_m: float = Field(9.0, ge=3.0, le=60.0, description="route to building front, before the random setback (m)")
    lot_spacing_m: float = Field(22.0, ge=5.0, le=200.0, description="building lots are proposed every this far along the route (m)")
    clearance_m: float = Field(4.0, ge=0.5, le=30.0, description="no object stands closer than this to any route point (m)")
    ground_smoothing_m: float = Field(15.0, ge=1.0, le=500.0, description="Gaussian radius smoothing route heights into the ground (m)")


class RouteConfig(Section):
    """A drive on the city's road network, with revisits in the same and the opposite direction."""

    duration_s: float = Field(180.0, gt=1.0, le=36000.0, description="drive length (s)")
    speed_min_mps: float = Field(5.0, gt=0.0, le=50.0, description="slowest cruise speed on straights (m/s)")
    speed_max_mps: float = Field(10.0, gt=0.0, le=50.0, description="fastest cruise speed (m/s)")
    speed_wavelength_m: float = Field(150.0, ge=10.0, le=10000.0, description="shortest wavelength of the cruise-speed variation (m)")
    max_accel_mps2: float = Field(1.5, gt=0.0, le=20.0, description="largest longitudinal acceleration / braking (m/s^2)")
    max_lateral_accel_mps2: float = Field(2.5, gt=0.0, le=20.0, description="largest lateral acceleration; slows the turns (m/s^2)")
    turn_radius_m: float = Field(8.0, ge=1.0, le=100.0, description="radius of the rounded turns at intersections (m)")
    lane_offset_m: float = Field(1.75, ge=0.0, le=20.0, description="path offset to the right of the road centre line (m)")
    lane_jitter_m: float = Field(0.75, ge=0.0, le=10.0, description="per straight run, the offset varies uniformly by up to this (m)")
    turn_probability: float = Field(0.6, ge=0.0, le=1.0, description="chance of turning at an intersection instead of going straight")
    loop_probability: float = Field(0.7, ge=0.0, le=1.0, description="when turning, chance of turning the same way as last time (closes block loops)")
    sensor_height_m: float = Field(1.73, ge=0.1, le=10.0, description="sensor origin above the ground (m)")
    min_same_direction_revisits: int = Field(1, ge=0, le=100, description="routes with fewer same-direction revisit events are re-drawn")
    min_opposite_direction_revisits: int = Field(1, ge=0, le=100, description="routes with fewer opposite-direction revisit events are re-drawn")
    min_revisit_event_s: float = Field(3.0, ge=0.0, le=600.0, description="revisit events shorter than this do not count towards the minimums (s)")
    max_attempts: int = Field(300, ge=1, le=100000, description="route draws before giving up")
    sample_rate_hz: float = Field(200.0, ge=20.0, le=2000.0, description="dense pose sampling used to interpolate within a sweep (Hz)")

    @model_validator(mode="after")
    def _ranges(self) -> RouteConfig:
        _check_range(self.speed_min_mps, self.speed_max_mps, "speed_min_mps/speed_max_mps")
        return self


class SpinningLidarConfig(Section):
    """A rotating multi-beam LiDAR (Velodyne / Ouster / Hesai style): one column of beams per firing."""

    model: Literal["spinning"] = "spinning"
    beams: int = Field(64, ge=1, le=512, description="number of beams (rings)")
    columns: int = Field(1024, ge=8, le=8192, description="firings per revolution (horizontal resolution)")
    fov_up_deg: float = Field(2.0, ge=-90.0, le=90.0, description="elevation of the top beam (deg)")
    fov_down_deg: float = Field(-24.8, ge=-90.0, le=90.0, description="elevation of the bottom beam (deg)")
    elevations_deg: tuple[float, ...] | None = Field(
        None, description="explicit beam elevations, top to bottom (deg); None = beams spread uniformly from fov_up_deg to fov_down_deg"
    )
    rate_hz: float = Field(10.0, gt=0.0, le=100.0, description="revolutions (= scans) per second (Hz)")
    clockwise: bool = Field(True, description="spin clockwise seen from above (azimuth decreasing in time), as Velodyne and Ouster do")
    start_azimuth_deg: float = Field(180.0, ge=-360.0, le=360.0, description="azimuth of the first firing in the sensor frame (deg; 180 = behind)")
    min_range_m: float = Field(1.0, ge=0.0, le=100.0, description="returns closer than this are dropped (m)")
    max_range_m: float = Field(120.0, gt=1.0, le=2000.0, description="no return beyond this (m)")

    @model_validator(mode="after")
    def _beams(self) -> SpinningLidarConfig:
        if self.elevations_deg is not None:
            if len(self.elevations_deg) != self.beams:
                raise ValueError(
                    f"elevations_deg has {len(self.elevations_deg)} values but beams = {self.beams}; give one elevation per beam, "
                    "or set elevations_deg to null to spread the beams uniformly over the FOV"
                )
            top, bottom = max(self.elevations_deg), min(self.elevations_deg)
            if abs(top - self.fov_up_deg) > 0.01 or abs(bottom - self.fov_down_deg) > 0.01:
                raise ValueError(
                    f"fov_up_deg/fov_down_deg ({self.fov_up_deg}, {self.fov_down_deg}) disagree with elevations_deg ({top}, {bottom}); "
                    "set elevations_deg to null to spread the beams uniformly over the FOV, or make the FOV match"
                )
        if self.elevations_deg is None and self.fov_down_deg > self.fov_up_deg:
            raise ValueError(f"fov_down_deg {self.fov_down_deg} is above fov_up_deg {self.fov_up_deg}; swap them")
        _check_range(self.min_range_m, self.max_range_m, "min_range_m/max_range_m")
        return self


class RosetteLidarConfig(Section):
    """A forward-looking non-repetitive scanner (Livox style): two counter-rotating prisms draw a rosette."""

    model: Literal["rosette"] = "rosette"
    points_per_scan: int = Field(10000, ge=100, le=200000, description="firings per scan")
    fov_deg: float = Field(70.4, gt=1.0, le=180.0, description="full cone angle of the circular field of view (deg)")
    rate_hz: float = Field(10.0, gt=0.0, le=100.0, description="scans per second (Hz)")
    prism_1_hz: float = Field(117.3, description="rotation rate of the first prism (Hz, sign = direction)")
    prism_2_hz: float = Field(-76.9, description="rotation rate of the second prism (Hz); incommensurate rates make the pattern non-repetitive")
    min_range_m: float = Field(1.0, ge=0.0, le=100.0, description="returns closer than this are dropped (m)")
    max_range_m: float = Field(200.0, gt=1.0, le=2000.0, description="no return beyond this (m)")

    @model_validator(mode="after")
    def _ranges(self) -> RosetteLidarConfig:
        _check_range(self.min_range_m, self.max_range_m, "min_range_m/max_range_m")
        if self.prism_1_hz == self.prism_2_hz:
            raise ValueError("prism_1_hz equals prism_2_hz: the pattern collapses to a circle; give different rates")
        return self


SensorConfig = Annotated[SpinningLidarConfig | RosetteLidarConfig, Field(discriminator="model")]


class NoiseConfig(Section):
    """Measurement imperfections applied to every ray."""

    range_sigma_m: float = Field(0.02, ge=0.0, le=5.0, description="Gaussian range noise, 1 sigma (m)")
    dropout_probability: float = Field(0.02, ge=0.0, le=1.0, description="chance a ray with a hit returns nothing")
    min_cos_incidence: float = Field(0.03, ge=0.0, le=1.0, description="hits more grazing than this cosine of incidence return nothing")
    intensity_sigma: float = Field(0.02, ge=0.0, le=1.0, description="Gaussian intensity noise, 1 sigma (intensity in [0, 1])")


class SimulationConfig(Section):
    """Everything ``simulate_sequence`` needs; deterministic for fixed seeds."""

    world: Literal["city", "corridor", "pose_file"] = Field("city", description="which world and route generator to use")
    world_seed: int = Field(0, ge=0, description="seed of the scene geometry")
    route_seed: int = Field(0, ge=0, description="seed of the route (city) and speed profile")
    noise_seed: int = Field(0, ge=0, description="seed of range noise and dropouts; each scan draws from (noise_seed, scan index)")
    city: CityConfig = CityConfig()
    corridor: CorridorConfig = CorridorConfig()
    pose_file: PoseFileConfig = PoseFileConfig()
    route: RouteConfig = RouteConfig()
    sensor: SensorConfig = SpinningLidarConfig()
    noise: NoiseConfig = NoiseConfig()
    start_time_s: float = Field(1_700_000_000.0, ge=0.0, description="time of the first sweep start (s, ROS epoch time)")
    max_scans: int | None = Field(None, ge=1, description="keep at most this many scans; None = the whole route")
    revisit_radius_m: float = Field(5.0, gt=0.0, le=100.0, description="scans closer than this are a true revisit (m)")
    revisit_min_gap_s: float = Field(30.0, ge=0.0, le=36000.0, description="and at least this far apart in time (s)")
    frame_id: str = Field("lidar", min_length=1, description="sensor frame of the clouds and child frame of the ground truth")
    world_frame_id: str = Field("world", min_length=1, description="frame of the ground-truth poses")

    @model_validator(mode="after")
    def _pose_file(self) -> SimulationConfig:
        if self.world == "pose_file" and self.pose_file.path is None:
            raise ValueError("world = 'pose_file' needs pose_file.path (e.g. a KITTI poses.txt)")
        return self


def _hdl64_elevations() -> tuple[float, ...]:
    """HDL-64E-like beam elevations (deg): an upper block of 32 from +2 to -8.33 at 1/3 deg and a
    lower block of 32 from -8.83 to -24.8 at about 1/2 deg, top to bottom."""
    upper = [2.0 - i / 3.0 for i in range(32)]
    lower = [-8.83 + i * (-24.8 + 8.83) / 31.0 for i in range(32)]
    return tuple(round(e, 4) for e in upper + lower)


SENSOR_PRESETS: dict[str, dict] = {
    "hdl64": {"model": "spinning", "beams": 64, "columns": 1024, "fov_up_deg": 2.0, "fov_down_deg": -24.8, "elevations_deg": _hdl64_elevations(), "max_range_m": 120.0},
    "hdl64_2048": {"model": "spinning", "beams": 64, "columns": 2048, "fov_up_deg": 2.0, "fov_down_deg": -24.8, "elevations_deg": _hdl64_elevations(), "max_range_m": 120.0},
    "vlp16": {"model": "spinning", "beams": 16, "columns": 1800, "fov_up_deg": 15.0, "fov_down_deg": -15.0, "max_range_m": 100.0},
    "hdl32": {"model": "spinning", "beams": 32, "columns": 1024, "fov_up_deg": 10.67, "fov_down_deg": -30.67, "max_range_m": 100.0},
    "os1_64": {"model": "spinning", "beams": 64, "columns": 1024, "fov_up_deg": 22.5, "fov_down_deg": -22.5, "max_range_m": 120.0},
    "os1_128": {"model": "spinning", "beams": 128, "columns": 1024, "fov_up_deg": 22.5, "fov_down_deg": -22.5, "max_range_m": 120.0},
    "livox_avia": {"model": "rosette", "points_per_scan": 10000, "fov_deg": 70.4, "max_range_m": 190.0},
}
"""Named sensor models: plain dicts so they can be overridden key by key before validation."""


def sensor_preset(name: str, **overrides: object) -> SpinningLidarConfig | RosetteLidarConfig:
    """A validated sensor config from ``SENSOR_PRESETS[name]`` with ``overrides`` applied.

    Raises:
        KeyError: unknown name (the message lists the known ones).
    """
    if name not in SENSOR_PRESETS:
        raise KeyError(f"unknown sensor preset {name!r}; choose one of {sorted(SENSOR_PRESETS)}")
    data = {**SENSOR_PRESETS[name], **overrides}
    return RosetteLidarConfig(**data) if data["model"] == "rosette" else SpinningLidarConfig(**data)


def _demo() -> dict:
    return {
        "world": "city",
        "city": {"blocks_x": 3, "blocks_y": 3, "block_min_m": 45.0, "block_max_m": 60.0},
        "route": {"duration_s": 180.0, "speed_min_mps": 7.0, "speed_max_mps": 10.0},
        "sensor": {**SENSOR_PRESETS["vlp16"], "columns": 1024},
        "noise": {"range_sigma_m": 0.03},
    }


def _corridor() -> dict:
    return {
        "world": "corridor",
        "sensor": {"model": "spinning", "beams": 32, "columns": 1024, "fov_up_deg": 15.0, "fov_down_deg": -25.0, "max_range_m": 60.0, "min_range_m": 0.3},
        "route": {"sensor_height_m": 0.6},
        "revisit_radius_m": 3.0,
        "revisit_min_gap_s": 20.0,
    }


SIMULATION_PRESETS = {"demo": _demo, "corridor": _corridor}
"""Named simulations: ``demo`` (a 3x3-block city drive of 180 s with same- and opposite-direction
revisits, 16 beams x 1024 columns: sparse enough that KISS-ICP drifts by about a metre) and ``corridor`` (three passes through identical bays)."""


def simulation_preset(name: str, overrides: dict | None = None) -> SimulationConfig:
    """A validated SimulationConfig from a named preset, deep-merged with ``overrides``.

    Example: ``simulation_preset("demo", {"world_seed": 3, "sensor": sensor_preset("os1_128").model_dump()})``.

    Raises:
        KeyError: unknown preset name.
        salsa_core.config.ConfigError: an override key or value is invalid.
    """
    if name not in SIMULATION_PRESETS:
        raise KeyError(f"unknown simulation preset {name!r}; choose one of {sorted(SIMULATION_PRESETS)}")
    data = SIMULATION_PRESETS[name]()
    if overrides:
        if "sensor" in overrides and overrides["sensor"].get("model", data["sensor"]["model"]) != data["sensor"]["model"]:
            data = {**data, "sensor": {}}
        data = deep_merge(data, overrides)
    return validate_config(data, SimulationConfig, source=f"simulation preset {name!r}")
