"""numpy poses and pipeline results -> ROS messages (nav_msgs, geometry_msgs, visualization_msgs).

Poses are (4, 4) float64 ``T_parent_child`` matrices (salsa_core.types convention); a message
with ``header.frame_id = parent`` and ``child_frame_id = child`` carries the same transform.
"""

from __future__ import annotations

import array
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion, Transform, TransformStamped, Vector3
from nav_msgs.msg import Odometry, Path
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from salsa_core.io.markers import LineMarker
from salsa_core.io.pointcloud2 import CloudMessage, PointCloud2Classes, encode_pointcloud2, to_pointcloud2
from salsa_core.io.stamps import RosTime
from salsa_core.io.trajectory import pose_from_xyzquat, pose_to_xyzquat, poses_to_xyzquat
from salsa_core.types import PointCloud

RCLPY_CLOUD_CLASSES = PointCloud2Classes(PointCloud2, PointField, Header, Time, data=lambda b: array.array("B", b))
"""The rclpy message classes for ``salsa_core.io.pointcloud2.to_pointcloud2``."""

ACCEPTED_RGBA = (0.1, 0.9, 0.1, 1.0)
REJECTED_RGBA = (0.9, 0.2, 0.1, 0.6)
LOOP_LINE_WIDTH_M = 0.3


def time_msg(stamp: float) -> Time:
    """builtin_interfaces/Time of float seconds (>= 0)."""
    ros_time = RosTime.from_seconds(stamp)
    return Time(sec=ros_time.sec, nanosec=ros_time.nanosec)


def cloud_msg(cloud: PointCloud | CloudMessage) -> PointCloud2:
    """sensor_msgs/PointCloud2 of a PointCloud (x, y, z float32, intensity and ``t`` when present)
    or of an already packed CloudMessage."""
    packed = cloud if isinstance(cloud, CloudMessage) else encode_pointcloud2(cloud)
    return to_pointcloud2(packed, RCLPY_CLOUD_CLASSES)


def pose_msg(T: np.ndarray) -> Pose:
    """geometry_msgs/Pose of a (4, 4) transform (translation in metres)."""
    return _pose_of_row(pose_to_xyzquat(T))


def pose_matrix(pose: Pose) -> np.ndarray:
    """(4, 4) float64 transform of a geometry_msgs/Pose, its quaternion normalised.

    Raises:
        salsa_core.io.trajectory.TrajectoryError (a ValueError): a non-finite value or a zero quaternion.
    """
    p, q = pose.position, pose.orientation
    return pose_from_xyzquat(np.array([p.x, p.y, p.z, q.x, q.y, q.z, q.w], dtype=np.float64))


def _pose_of_row(xyzquat: np.ndarray) -> Pose:
    x, y, z, qx, qy, qz, qw = (float(v) for v in xyzquat)
    return Pose(position=Point(x=x, y=y, z=z), orientation=Quaternion(x=qx, y=qy, z=qz, w=qw))


def transform_msg(T: np.ndarray) -> Transform:
    """geometry_msgs/Transform of a (4, 4) transform."""
    x, y, z, qx, qy, qz, qw = (float(v) for v in pose_to_xyzquat(T))
    return Transform(translation=Vector3(x=x, y=y, z=z), rotation=Quaternion(x=qx, y=qy, z=qz, w=qw))


def odometry_msg(T_parent_child: np.ndarray, stamp: Time, parent: str, child: str) -> Odometry:
    """nav_msgs/Odometry with the pose ``T_parent_child``; twist and covariances are left zero."""
    msg = Odometry(header=Header(stamp=stamp, frame_id=parent), child_frame_id=child)
    msg.pose.pose = pose_msg(T_parent_child)
    return msg


def transform_stamped(T_parent_child: np.ndarray, stamp: Time, parent: str, child: str) -> TransformStamped:
    """geometry_msgs/TransformStamped of ``T_parent_child`` (a TF edge parent -> child)."""
    return TransformStamped(header=Header(stamp=stamp, frame_id=parent), child_frame_id=child, transform=transform_msg(T_parent_child))


def path_msg(poses: Mapping[int, np.ndarray], stamps: Mapping[int, float], stamp: Time, frame_id: str) -> Path:
    """nav_msgs/Path through keyframe poses in id order.

    Args:
        poses: ``{keyframe id: T_frame_sensor (4, 4)}``.
        stamps: ``{keyframe id: stamp (s)}``; ids missing here are stamped with ``stamp``.
        stamp: header stamp of the path.
        frame_id: the frame of the poses.
    """
    path = Path(header=Header(stamp=stamp, frame_id=frame_id))
    ids = sorted(poses)
    rows = poses_to_xyzquat(np.array([poses[i] for i in ids]).reshape(-1, 4, 4))  # one conversion for the whole path
    for keyframe_id, row in zip(ids, rows):
        pose_stamp = time_msg(stamps[keyframe_id]) if keyframe_id in stamps else stamp
        path.poses.append(PoseStamped(header=Header(stamp=pose_stamp, frame_id=frame_id), pose=_pose_of_row(row)))
    return path


@dataclass(frozen=True)
class LoopEdge:
    """A verified loop candidate between two keyframes.

    Attributes:
        query_id: the newer keyframe.
        match_id: the keyframe it was matched with.
        accepted: True when the verifier accepted it.
    """

    query_id: int
    match_id: int
    accepted: bool


def loop_line_markers(
    edges: Sequence[LoopEdge], poses: Mapping[int, np.ndarray], frame_id: str, include_rejected: bool
) -> list[LineMarker]:
    """Loop edges as LINE_LIST markers between keyframe positions.

    Namespace ``accepted`` (green) and ``rejected`` (red, with the rejected edges when
    ``include_rejected``, else empty); each marker is present even when empty, so a viewer clears
    old lines, also those of rejected edges once ``include_rejected`` is turned off. Edges with an
    endpoint missing from ``poses`` (``{id: T_frame_sensor (4, 4)}``) are left out.
    """
    markers = []
    for accepted, namespace, rgba in ((True, "accepted", ACCEPTED_RGBA), (False, "rejected", REJECTED_RGBA)):
        shown = accepted or include_rejected
        chosen = [e for e in edges if shown and e.accepted == accepted and e.query_id in poses and e.match_id in poses]
        a = np.array([poses[e.query_id][:3, 3] for e in chosen]).reshape(-1, 3)
        b = np.array([poses[e.match_id][:3, 3] for e in chosen]).reshape(-1, 3)
        markers.append(LineMarker(namespace, 0, a, b, rgba, frame_id, LOOP_LINE_WIDTH_M))
    return markers


def marker_array_msg(markers: Sequence[LineMarker], stamp: Time) -> MarkerArray:
    """visualization_msgs/MarkerArray of LINE_LIST markers (action ADD, identity pose)."""
    items = []
    for marker in markers:
        msg = Marker(header=Header(stamp=stamp, frame_id=marker.frame_id), ns=marker.ns, id=int(marker.id), type=Marker.LINE_LIST, action=Marker.ADD)
        msg.pose.orientation.w = 1.0
        msg.scale.x = float(marker.width_m)
        r, g, b, a = (float(c) for c in marker.rgba)
        msg.color = ColorRGBA(r=r, g=g, b=b, a=a)
        msg.points = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in marker.segment_points]
        items.append(msg)
    return MarkerArray(markers=items)
