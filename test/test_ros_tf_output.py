"""TF output: tf2_ros when importable, a /tf publisher with tf2_msgs alone, else one warning and no-op."""

from __future__ import annotations

import sys
import types

import pytest

pytest.importorskip("rclpy")

from salsa_ros import tf_output  # noqa: E402
from salsa_ros.tf_output import TfOutput  # noqa: E402


class _Logger:
    def __init__(self):
        self.warnings: list[str] = []

    def warning(self, message: str) -> None:
        self.warnings.append(message)


class _Node:
    """The two things TfOutput asks of an rclpy node."""

    def __init__(self):
        self.logger = _Logger()
        self.publishers: list[tuple] = []

    def get_logger(self) -> _Logger:
        return self.logger

    def create_publisher(self, msg_type, topic, qos):
        sent: list = []
        self.publishers.append((msg_type, topic, sent))
        return types.SimpleNamespace(publish=sent.append)


def _without(monkeypatch, *modules: str) -> None:
    real = tf_output.importlib.import_module

    def fake(name, *args):
        if name in modules:
            raise ImportError(f"No module named {name!r}")
        return real(name, *args)

    monkeypatch.setattr(tf_output.importlib, "import_module", fake)


def test_without_tf_packages_it_warns_once_and_sends_nothing(monkeypatch):
    _without(monkeypatch, "tf2_ros", "tf2_msgs.msg")
    node = _Node()
    tf = TfOutput(node)
    assert tf.backend == "none"
    for _ in range(3):
        tf.send([object()])
    assert len(node.logger.warnings) == 1 and "tf2_ros" in node.logger.warnings[0]
    assert node.publishers == []


def test_disabled_tf_is_silent(monkeypatch):
    _without(monkeypatch, "tf2_ros", "tf2_msgs.msg")
    node = _Node()
    assert TfOutput(node, enabled=False).backend == "none" and node.logger.warnings == []


def test_tf2_ros_broadcaster_is_preferred(monkeypatch):
    sent: list = []

    class Broadcaster:
        def __init__(self, node):
            self.node = node

        def sendTransform(self, transforms):  # noqa: N802 (tf2_ros spelling)
            sent.append(transforms)

    monkeypatch.setitem(sys.modules, "tf2_ros", types.SimpleNamespace(TransformBroadcaster=Broadcaster))
    node = _Node()
    tf = TfOutput(node)
    tf.send(("a", "b"))
    assert tf.backend == "tf2_ros" and sent == [["a", "b"]] and node.logger.warnings == []


def test_tf2_msgs_alone_publishes_tf_messages_on_tf(monkeypatch):
    _without(monkeypatch, "tf2_ros")

    class TFMessage:
        def __init__(self, transforms):
            self.transforms = transforms

    monkeypatch.setitem(sys.modules, "tf2_msgs.msg", types.SimpleNamespace(TFMessage=TFMessage))
    node = _Node()
    tf = TfOutput(node)
    tf.send(("a", "b"))
    (msg_type, topic, published), = node.publishers
    assert tf.backend == "tf2_msgs" and msg_type is TFMessage and topic == "/tf"
    assert [m.transforms for m in published] == [["a", "b"]]
