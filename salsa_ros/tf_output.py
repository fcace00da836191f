"""Publish TF (map->odom, odom->sensor) with whatever this Python environment offers.

Order of preference: ``tf2_ros.TransformBroadcaster`` (a full ROS install), else a plain
publisher of ``tf2_msgs/TFMessage`` on ``/tf`` (same wire format), else nothing: the PyPI ROS
wheels ship neither, and the node then says so once and goes on (the odometry topics carry the
same poses).
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from typing import Any

from geometry_msgs.msg import TransformStamped
from rclpy.node import Node
from rclpy.qos import QoSProfile

TF_TOPIC = "/tf"
TF_QOS_DEPTH = 100


def _optional(module: str) -> Any | None:
    try:
        return importlib.import_module(module)
    except ImportError:
        return None


class TfOutput:
    """Sends TransformStamped messages on /tf through the best backend available.

    Attributes:
        backend: ``"tf2_ros"``, ``"tf2_msgs"`` or ``"none"``.
    """

    def __init__(self, node: Node, enabled: bool = True):
        self._send = None
        self.backend = "none"
        if not enabled:
            return
        tf2_ros = _optional("tf2_ros")
        tf2_msgs = _optional("tf2_msgs.msg")
        if tf2_ros is not None:
            broadcaster = tf2_ros.TransformBroadcaster(node)
            self._send = broadcaster.sendTransform
            self.backend = "tf2_ros"
        elif tf2_msgs is not None:
            publisher = node.create_publisher(tf2_msgs.TFMessage, TF_TOPIC, QoSProfile(depth=TF_QOS_DEPTH))
            self._send = lambda transforms: publisher.publish(tf2_msgs.TFMessage(transforms=list(transforms)))
            self.backend = "tf2_msgs"
        else:
            node.get_logger().warning(
                "neither tf2_ros nor tf2_msgs is importable (the PyPI ROS wheels lack them): TF map->odom and "
                "odom->sensor are not published; use ~/odometry and ~/odometry_corrected, or run in a full ROS install"
            )

    def send(self, transforms: Sequence[TransformStamped]) -> None:
        """Publish the transforms (no-op without a backend)."""
        if self._send is not None:
            self._send(list(transforms))
