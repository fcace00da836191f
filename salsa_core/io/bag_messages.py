"""Build and read ROS 2 Jazzy messages as rosbags typestore objects (pure Python, no rclpy).

Poses are (4, 4) float64 ``T_parent_child``; stamps are float seconds.
"""

from __future__ import annotations

from functools import cache
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from salsa_core.io.markers import LineMarker
from salsa_core.io.pointcloud2 import CloudMessage, PointCloud2Classes, to_pointcloud2
from salsa_core.io.stamps import RosTime
from salsa_core.io.trajectory import pose_from_xyzquat, pose_to_xyzquat

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
PATH = "nav_msgs/msg/Path"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"


@cache
def jazzy_typestore() -> Typestore:
    """The rosbags typestore of ROS 2 Jazzy message definitions."""
    return get_typestore(Stores.ROS2_JAZZY)


def _type(name: str) -> Any:
    return jazzy_typestore().types[name]


def header(stamp: float, frame_id: str) -> Any:
    """std_msgs/Header at ``stamp`` (s) in ``frame_id``."""
    time = RosTime.from_seconds(stamp)
    return _type("std_msgs/msg/Header")(
        stamp=_type("builtin_interfaces/msg/Time")(sec=time.sec, nanosec=time.nanosec), frame_id=frame_id
    )


def pose(T_parent_child: np.ndarray) -> Any:
    """geometry_msgs/Pose of a (4, 4) pose."""
    x, y, z, qx, qy, qz, qw = (float(v) for v in pose_to_xyzquat(T_parent_child))
    return _type("geometry_msgs/msg/Pose")(
        position=_type("geometry_msgs/msg/Point")(x=x, y=y, z=z),
        orientation=_type("geometry_msgs/msg/Quaternion")(x=qx, y=qy, z=qz, w=qw),
    )


def matrix_from_pose(msg: Any) -> np.ndarray:
    """(4, 4) float64 pose of a geometry_msgs/Pose (or any object with position/orientation)."""
    p, q = msg.position, msg.orientation
    return pose_from_xyzquat(np.array([p.x, p.y, p.z, q.x, q.y, q.z, q.w]))


def pointcloud2(message: CloudMessage) -> Any:
    """sensor_msgs/PointCloud2 from a packed CloudMessage."""
    classes = PointCloud2Classes(
        pointcloud2=_type(POINTCLOUD2),
        point_field=_type("sensor_msgs/msg/PointField"),
        header=_type("std_msgs/msg/Header"),
        time=_type("builtin_interfaces/msg/Time"),
        data=lambda raw: np.frombuffer(raw, dtype=np.uint8),
    )
    return to_pointcloud2(message, classes)


def odometry(stamp: float, T_parent_child: np.ndarray, frame_id: str, child_frame_id: str) -> Any:
    """nav_msgs/Odometry with pose ``T_parent_child`` (frame_id <- child_frame_id), zero twist and covariances."""
    vector3 = _type("geometry_msgs/msg/Vector3")
    return _type(ODOMETRY)(
        header=header(stamp, frame_id),
        child_frame_id=child_frame_id,
        pose=_type("geometry_msgs/msg/PoseWithCovariance")(pose=pose(T_parent_child), covariance=np.zeros(36)),
        twist=_type("geometry_msgs/msg/TwistWithCovariance")(
            twist=_type("geometry_msgs/msg/Twist")(linear=vector3(x=0.0, y=0.0, z=0.0), angular=vector3(x=0.0, y=0.0, z=0.0)),
            covariance=np.zeros(36),
        ),
    )


def pose_stamped(stamp: float, T_frame_child: np.ndarray, frame_id: str) -> Any:
    """geometry_msgs/PoseStamped of a (4, 4) pose in ``frame_id``."""
    return _type(POSE_STAMPED)(header=header(stamp, frame_id), pose=pose(T_frame_child))


def path(stamp: float, poses: list[np.ndarray], frame_id: str) -> Any:
    """nav_msgs/Path of (4, 4) ``T_frame_sensor`` poses, every PoseStamped at ``stamp``."""
    return _type(PATH)(header=header(stamp, frame_id), poses=[pose_stamped(stamp, T, frame_id) for T in poses])


def tf_message(stamp: float, T_parent_child: np.ndarray, parent: str, child: str) -> Any:
    """tf2_msgs/TFMessage with one transform ``parent <- child``."""
    x, y, z, qx, qy, qz, qw = (float(v) for v in pose_to_xyzquat(T_parent_child))
    transform = _type("geometry_msgs/msg/Transform")(
        translation=_type("geometry_msgs/msg/Vector3")(x=x, y=y, z=z),
        rotation=_type("geometry_msgs/msg/Quaternion")(x=qx, y=qy, z=qz, w=qw),
    )
    return _type(TF_MESSAGE)(
        transforms=[_type("geometry_msgs/msg/TransformStamped")(header=header(stamp, parent), child_frame_id=child, transform=transform)]
    )


def marker_array(stamp: float, markers: list[LineMarker]) -> Any:
    """visualization_msgs/MarkerArray of LINE_LIST markers (action ADD, identity pose, no lifetime)."""
    marker_type = _type("visualization_msgs/msg/Marker")
    point = _type("geometry_msgs/msg/Point")
    items = []
    for marker in markers:
        r, g, b, a = (float(c) for c in marker.rgba)
        items.append(marker_type(
            header=header(stamp, marker.frame_id),
            ns=marker.ns,
            id=int(marker.id),
            type=marker_type.LINE_LIST,
            action=marker_type.ADD,
            pose=pose(np.eye(4)),
            scale=_type("geometry_msgs/msg/Vector3")(x=float(marker.width_m), y=0.0, z=0.0),
            color=_type("std_msgs/msg/ColorRGBA")(r=r, g=g, b=b, a=a),
            lifetime=_type("builtin_interfaces/msg/Duration")(sec=0, nanosec=0),
            frame_locked=False,
            points=[point(x=float(x), y=float(y), z=float(z)) for x, y, z in marker.segment_points],
            colors=[],
            texture_resource="",
            texture=_type("sensor_msgs/msg/CompressedImage")(
                header=header(stamp, marker.frame_id), format="", data=np.zeros(0, dtype=np.uint8)
            ),
            uv_coordinates=[],
            text="",
            mesh_resource="",
            mesh_file=_type("visualization_msgs/msg/MeshFile")(filename="", data=np.zeros(0, dtype=np.uint8)),
            mesh_use_embedded_materials=False,
        ))
    return _type(MARKER_ARRAY)(markers=items)
