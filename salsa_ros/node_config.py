"""Node-level settings of `loop_node` (topics, QoS, frames, session and map files, input limits).

The pipeline's own settings live in ``salsa_core.config.PipelineConfig``; both are exposed as ROS
parameters by ``salsa_ros.parameters``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from salsa_core.config.base import Section
from salsa_core.geometry import mounting_pose, planar_pose
from salsa_core.map_cloud import MAP_VOXEL_SIZE_M


def _check_pose(name: str, text: str, parse: Callable[[str], np.ndarray]) -> None:
    """ValueError naming the parameter ``name`` when ``parse`` refuses its ``text``."""
    try:
        parse(text)
    except ValueError as error:
        raise ValueError(f"{name} {error}") from None


class NodeConfig(Section):
    input_topic: str = Field("/points", min_length=1, description="sensor_msgs/PointCloud2 topic to subscribe to")
    qos_reliability: Literal["best_effort", "reliable"] = Field(
        "best_effort", description="reliability of the cloud subscription: best_effort (sensor data) or reliable"
    )
    qos_depth: int = Field(5, ge=1, le=1000, description="clouds kept in the subscription queue (KEEP_LAST depth), and clouds waiting for the odometry thread at most (the oldest is dropped and counted beyond)")
    map_frame: str = Field("map", min_length=1, description="frame of the corrected odometry and the path (REP-105 map)")
    odom_frame: str = Field("odom", min_length=1, description="frame of the KISS-ICP odometry (REP-105 odom)")
    sensor_frame: str = Field(
        "",
        description="child frame of the odometry and TF without base_frame; empty = the clouds' header.frame_id (a leading '/' dropped). "
        "The poses are the LiDAR's own: naming e.g. base_link here relabels them and applies no extrinsic (base_frame does)",
    )
    base_frame: str = Field(
        "",
        description="the robot's body frame: when set, the odometry, TF, path, markers and map are the body's (REP-105: odom and map "
        "start at the body's pose), with the LiDAR mounted at base_to_sensor; empty = the LiDAR's own poses",
    )
    base_to_sensor: str = Field(
        "0,0,0,0,0,0",
        description="x,y,z,roll_deg,pitch_deg,yaw_deg: the LiDAR's pose in base_frame (m, deg; URDF fixed-axis roll, pitch, yaw), "
        "used when base_frame is set",
    )
    publish_tf: bool = Field(True, description="broadcast map->odom and odom->sensor on /tf when a TF backend is importable")
    publish_rejected: bool = Field(False, description="also draw rejected loop candidates on ~/loop_closures (red)")
    map_file: str = Field("", description="session file loaded at start (multi-session relocalisation); empty = start empty")
    session_file: str = Field("salsa_session.bin", min_length=1, description="file written by the ~/save_session service and on shutdown")
    save_on_shutdown: bool = Field(False, description="write session_file when the node shuts down")
    map_pcd_file: str = Field(
        "salsa_map.pcd", min_length=1,
        description="file written by the ~/save_map service: the loop-corrected map cloud (binary PCD, x y z in map_frame, m), also published on ~/map",
    )
    map_cloud_voxel_m: float = Field(
        MAP_VOXEL_SIZE_M, gt=0.01, le=100.0, description="~/save_map keeps one point per voxel of this edge in the map frame (m)"
    )
    map_cloud_period_s: float = Field(
        0.0, ge=0.0, le=3600.0,
        description="~/map is also rebuilt and published at most once per this period while keyframes come (s); each rebuild "
        "takes the keyframe worker about 1 ms per keyframe; 0 = only on ~/save_map",
    )
    max_points: int = Field(
        300_000, ge=1000, le=10_000_000, description="clouds with more points are subsampled to this many (points)"
    )
    diagnostics_period_s: float = Field(1.0, gt=0.0, le=60.0, description="period of /diagnostics messages (s)")
    map_publish_period_s: float = Field(
        1.0, ge=0.0, le=600.0,
        description="~/path and ~/loop_closures are republished at most once per this period when the keyframe worker changed them (s); 0 = at every change (checked every 0.1 s)",
    )
    warn_throttle_s: float = Field(5.0, ge=0.0, le=3600.0, description="at most one warning per skip reason per this period (s)")
    initial_pose: str = Field(
        "", description="x,y,z,yaw_deg (m, m, m, deg): where base_frame (or the LiDAR without it) starts in the map_file's map frame, applied at start and at "
        "each ~/reset as an /initialpose message is (a robot that starts at its dock); empty = none",
    )

    @model_validator(mode="after")
    def _distinct_frames(self) -> NodeConfig:
        frames = {"map_frame": self.map_frame, "odom_frame": self.odom_frame, "sensor_frame": self.sensor_frame}
        for name, frame in {**frames, "base_frame": self.base_frame}.items():
            if frame.startswith("/"):
                raise ValueError(f"{name} {frame!r} starts with '/', which tf2 refuses; write {frame.lstrip('/')!r}")
        if self.map_frame == self.odom_frame or self.sensor_frame in (self.map_frame, self.odom_frame):
            raise ValueError(f"map_frame, odom_frame and sensor_frame must differ (REP-105), got {frames}")
        if self.base_frame in (self.map_frame, self.odom_frame):
            raise ValueError(f"base_frame {self.base_frame!r} must differ from map_frame and odom_frame (REP-105)")
        return self

    @property
    def T_base_sensor(self) -> np.ndarray | None:
        """(4, 4) ``base_to_sensor`` when ``base_frame`` is set, else None (the outputs are the LiDAR's)."""
        return mounting_pose(self.base_to_sensor) if self.base_frame else None

    @model_validator(mode="after")
    def _poses_parse(self) -> NodeConfig:
        _check_pose("base_to_sensor", self.base_to_sensor, mounting_pose)
        if self.initial_pose:
            _check_pose("initial_pose", self.initial_pose, planar_pose)
        return self

    @property
    def T_map_initial(self) -> np.ndarray | None:
        """(4, 4) ``initial_pose`` as a transform (of base_frame, or of the LiDAR without it), or None when it is empty."""
        return planar_pose(self.initial_pose) if self.initial_pose else None
