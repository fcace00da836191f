"""Read and write ROS 2 bags (sqlite3 or MCAP storage) with the pure-Python ``rosbags`` library.

Messages are (de)serialised as CDR with the ROS 2 Jazzy typestore, so bags written here play
back in ROS 2 and deserialise in rclpy. Stamps are float seconds; each message's bag receive
time is its header stamp.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

import numpy as np
from rosbags.interfaces import Connection
from rosbags.rosbag2 import Reader, StoragePlugin, Writer

from salsa_core.io import bag_messages
from salsa_core.io.markers import LineMarker
from salsa_core.io.pointcloud2 import decode_pointcloud2, encode_pointcloud2
from salsa_core.io.stamps import RosTime
from salsa_core.io.trajectory import StampedPose, TrajectoryError
from salsa_core.types import PointCloud

logger = logging.getLogger(__name__)

BagStorage = Literal["mcap", "sqlite3"]
_STORAGE_PLUGINS = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
_POSE_TYPES = (bag_messages.ODOMETRY, bag_messages.POSE_STAMPED)


class BagError(ValueError):
    """A bag cannot be opened, lacks a topic, or a topic has the wrong type; the message says which."""


_STORAGE_SUFFIXES = (".mcap", ".db3")


def _unreadable_advice(path: Path) -> str:
    """What to do about a bag that failed to open: recover its storage file when it is there (a
    bag folder with metadata.yaml, or the file itself), else pass a real bag."""
    if path.is_file():
        files = [path] if path.suffix in _STORAGE_SUFFIXES else []
    else:
        files = sorted(child for child in path.iterdir() if child.suffix in _STORAGE_SUFFIXES) if (path / "metadata.yaml").is_file() else []
    if not files:
        return "pass a bag folder with metadata.yaml or a .mcap/.db3 file"
    return (
        "its storage file may be truncated or corrupt (a recording stopped before the bag was closed): record it again, "
        "or recover its messages into a new bag (MCAP: `mcap recover FILE.mcap -o NEW.mcap`; "
        "sqlite3: `sqlite3 FILE.db3 .recover | sqlite3 NEW.db3`) and read that"
    )


def _open(path: str | Path) -> Reader:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"bag {path} not found")
    try:
        reader = Reader(path)
        reader.open()
    except Exception as error:  # a damaged index fails in the storage's parsing with any error (struct, Overflow, Memory)
        raise BagError(f"{path} is not a readable ROS 2 bag ({type(error).__name__}: {error}); {_unreadable_advice(path)}") from None
    return reader


def _messages(reader: Reader, path: str | Path, connections: list[Any]) -> Iterator[tuple[Any, bytes]]:
    """(connection, raw CDR bytes) of every message on ``connections``, in bag order.

    Raises:
        BagError: the storage file fails part-way (a page or chunk past the index is missing or
            damaged, e.g. a copy that stopped early); the message says how many were read.
    """
    messages = reader.messages(connections=connections)
    count = 0
    while True:
        try:
            connection, _, raw = next(messages)
        except StopIteration:
            return
        except Exception as error:  # the storage layer's own errors (apsw, struct, ReaderError) all mean the same
            raise BagError(
                f"{path} could not be read past message {count} ({type(error).__name__}: {error}); {_unreadable_advice(Path(path))}"
            ) from error
        count += 1
        yield connection, raw


def _topic_types(reader: Reader) -> dict[str, str]:
    """Each topic's message type; a topic whose connections carry several types gets them all,
    sorted and joined by ``", "``."""
    types: dict[str, set[str]] = {}
    for connection in reader.connections:
        types.setdefault(connection.topic, set()).add(connection.msgtype)
    return {topic: ", ".join(sorted(msgtypes)) for topic, msgtypes in types.items()}


def _describe(topics: dict[str, str]) -> str:
    return ", ".join(f"{topic} [{msgtype}]" for topic, msgtype in sorted(topics.items())) or "none"


def _topic_connections(reader: Reader, path: str | Path, topic: str, msgtypes: tuple[str, ...] | None) -> list[Any]:
    """The connections of ``topic``; BagError when it is absent or any of them is not of one of ``msgtypes`` (None: any)."""
    connections = [c for c in reader.connections if c.topic == topic]
    if not connections:
        raise BagError(f"bag {path} has no topic {topic!r}; its topics are: {_describe(_topic_types(reader))}")
    found = sorted({c.msgtype for c in connections})
    if msgtypes is not None and not set(found) <= set(msgtypes):
        kinds = f"type {found[0]}" if len(found) == 1 else f"messages of several types ({', '.join(found)})"
        raise BagError(f"topic {topic!r} in {path} has {kinds}, expected {' or '.join(msgtypes)}")
    return connections


def bag_topics(path: str | Path) -> dict[str, str]:
    """Every topic of the bag at ``path`` with its message type (e.g. ``sensor_msgs/msg/PointCloud2``);
    a topic recorded with several types maps to all of them, sorted and joined by ``", "``."""
    reader = _open(path)
    try:
        return _topic_types(reader)
    finally:
        reader.close()


def count_messages(path: str | Path, topic: str) -> int:
    """Number of messages on ``topic`` (from the bag index; for progress bars)."""
    reader = _open(path)
    try:
        return sum(c.msgcount for c in _topic_connections(reader, path, topic, None))
    finally:
        reader.close()


def read_pointclouds(path: str | Path, topic: str = "/points", max_points: int | None = None) -> Iterator[PointCloud]:
    """Iterate every sensor_msgs/PointCloud2 on ``topic`` as a PointCloud, in bag order.

    The bag and topic are checked when this is called, before iteration starts.

    Args:
        path: bag folder (or .mcap / .db3 file).
        topic: the cloud topic.
        max_points: per-cloud cap, see ``decode_pointcloud2``.

    Raises:
        BagError: not a bag, no such topic (the message lists the bag's topics), or not PointCloud2;
            during iteration, a storage file that fails part-way (damaged or cut short).
    """
    reader = _open(path)
    try:
        _topic_connections(reader, path, topic, (bag_messages.POINTCLOUD2,))
    finally:
        reader.close()
    return _iter_pointclouds(path, topic, max_points)


def _iter_pointclouds(path: str | Path, topic: str, max_points: int | None) -> Iterator[PointCloud]:
    reader = _open(path)
    typestore = bag_messages.jazzy_typestore()
    try:
        connections = _topic_connections(reader, path, topic, (bag_messages.POINTCLOUD2,))
        for connection, raw in _messages(reader, path, connections):
            yield decode_pointcloud2(typestore.deserialize_cdr(raw, connection.msgtype), max_points=max_points)
    finally:
        reader.close()


def read_odometry(path: str | Path, topic: str) -> list[StampedPose]:
    """Every nav_msgs/Odometry (or geometry_msgs/PoseStamped) on ``topic`` as header stamp + pose.

    Returns:
        StampedPose list in bag order; ``T_parent_child`` maps ``child_frame_id`` points into
        ``header.frame_id``.

    Raises:
        BagError: not a bag, no such topic, not one of those types, a pose without a rotation
            (all-zero or non-finite quaternion; the message names it), or a storage file that
            fails part-way (damaged or cut short).
    """
    reader = _open(path)
    typestore = bag_messages.jazzy_typestore()
    try:
        connections = _topic_connections(reader, path, topic, _POSE_TYPES)
        poses = []
        for connection, raw in _messages(reader, path, connections):
            msg = typestore.deserialize_cdr(raw, connection.msgtype)
            pose = msg.pose.pose if connection.msgtype == bag_messages.ODOMETRY else msg.pose
            stamp = RosTime.from_msg(msg.header.stamp).seconds
            try:
                T_parent_child = bag_messages.matrix_from_pose(pose)
            except TrajectoryError as error:
                raise BagError(
                    f"topic {topic!r} message {len(poses)} (stamp {stamp!r} s) in {path}: {error}; its source published a pose "
                    "before it had one (e.g. while initialising): record the topic again, or filter out those messages"
                ) from None
            poses.append(StampedPose(stamp=stamp, T_parent_child=T_parent_child))
        return poses
    finally:
        reader.close()


class BagWriter:
    """Write a ROS 2 bag; use as a context manager.

    The bag is written into a hidden folder beside ``path`` (``.NAME.partial``) and moved to
    ``path`` only when the ``with`` block ends without an exception. One that raises (Ctrl-C
    included) removes what was written and leaves ``path`` as it was, an existing bag there
    included.

    Args:
        path: the bag folder to create.
        storage: ``mcap`` or ``sqlite3``.
        overwrite: replace an existing bag at ``path`` once the new one is complete (only a folder
            holding metadata.yaml is ever removed).

    Example:
        with BagWriter("out_bag") as bag:
            bag.write_pointcloud("/points", cloud)
            bag.write_odometry("/odom", cloud.stamp, T_odom_sensor, "odom", "sensor")
    """

    def __init__(self, path: str | Path, storage: BagStorage = "mcap", overwrite: bool = False):
        if storage not in _STORAGE_PLUGINS:
            raise BagError(f"storage {storage!r} is not one of {sorted(_STORAGE_PLUGINS)}")
        self.path = Path(path)
        self.storage = storage
        self.overwrite = overwrite
        self.staging = self.path.parent / f".{self.path.name}.partial"
        self._writer: Writer | None = None
        self._connections: dict[str, Connection] = {}

    def __enter__(self) -> BagWriter:
        if self.path.exists():
            if not self.overwrite:
                raise BagError(f"{self.path} exists; pass overwrite=True to replace it or choose another path")
            if not (self.path / "metadata.yaml").is_file():
                raise BagError(f"{self.path} exists and is not a bag (no metadata.yaml); refusing to delete it")
        self._clear_staging()
        self.staging.mkdir(parents=True)
        self._writer = Writer(self.staging / self.path.name, version=Writer.VERSION_LATEST, storage_plugin=_STORAGE_PLUGINS[self.storage])
        self._writer.open()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        writer, self._writer = self._writer, None
        topics = sorted(self._connections)
        self._connections.clear()
        if writer is None:
            return
        try:
            writer.close()
            if exc_type is None:
                self._move_into_place()
        finally:
            shutil.rmtree(self.staging, ignore_errors=True)
        if exc_type is None:
            logger.info("wrote bag %s (%s): topics %s", self.path, self.storage, topics)
        else:
            left = "the bag already there is kept" if self.path.exists() else "nothing is left there"
            logger.warning("bag %s not written (%s): %s", self.path, exc_type.__name__, left)

    def _move_into_place(self) -> None:
        """The finished bag from the staging folder to ``path``, replacing the bag there (checked on entry)."""
        if self.path.exists():
            shutil.rmtree(self.path)
        (self.staging / self.path.name).rename(self.path)
        self.staging.rmdir()

    def _clear_staging(self) -> None:
        """Remove the staging folder a killed writer left (it holds at most the bag folder)."""
        if not self.staging.exists():
            return
        left = sorted(child.name for child in self.staging.iterdir())
        if left not in ([], [self.path.name]):
            raise BagError(f"{self.staging} holds {left}, not only an unfinished bag; move them away or delete the folder")
        shutil.rmtree(self.staging)

    def write_message(self, topic: str, msgtype: str, msg: Any, stamp: float) -> None:
        """Serialise ``msg`` (a Jazzy typestore object of ``msgtype``) on ``topic`` at bag time ``stamp`` (s)."""
        if self._writer is None:
            raise BagError("BagWriter is not open; use it as `with BagWriter(path) as bag:`")
        connection = self._connections.get(topic)
        if connection is None:
            connection = self._writer.add_connection(topic, msgtype, typestore=bag_messages.jazzy_typestore())
            self._connections[topic] = connection
        elif connection.msgtype != msgtype:
            raise BagError(f"topic {topic!r} already carries {connection.msgtype}; cannot also write {msgtype}")
        raw = bag_messages.jazzy_typestore().serialize_cdr(msg, msgtype)
        self._writer.write(connection, RosTime.from_seconds(stamp).nanoseconds, raw)

    def write_pointcloud(self, topic: str, cloud: PointCloud, time_field: str = "t") -> None:
        """Write ``cloud`` as sensor_msgs/PointCloud2 (see ``encode_pointcloud2`` for the layout)."""
        msg = bag_messages.pointcloud2(encode_pointcloud2(cloud, time_field=time_field))
        self.write_message(topic, bag_messages.POINTCLOUD2, msg, cloud.stamp)

    def write_odometry(self, topic: str, stamp: float, T_parent_child: np.ndarray, frame_id: str, child_frame_id: str) -> None:
        """Write nav_msgs/Odometry: the (4, 4) pose of ``child_frame_id`` in ``frame_id`` at ``stamp`` (s)."""
        msg = bag_messages.odometry(stamp, T_parent_child, frame_id, child_frame_id)
        self.write_message(topic, bag_messages.ODOMETRY, msg, stamp)

    def write_path(self, topic: str, stamp: float, poses: list[np.ndarray], frame_id: str) -> None:
        """Write nav_msgs/Path of (4, 4) poses in ``frame_id``."""
        self.write_message(topic, bag_messages.PATH, bag_messages.path(stamp, poses, frame_id), stamp)

    def write_tf(self, stamp: float, T_parent_child: np.ndarray, parent: str, child: str) -> None:
        """Write one transform ``parent <- child`` on /tf (tf2_msgs/TFMessage)."""
        msg = bag_messages.tf_message(stamp, T_parent_child, parent, child)
        self.write_message("/tf", bag_messages.TF_MESSAGE, msg, stamp)

    def write_markers(self, topic: str, stamp: float, markers: list[LineMarker]) -> None:
        """Write visualization_msgs/MarkerArray of LINE_LIST markers."""
        self.write_message(topic, bag_messages.MARKER_ARRAY, bag_messages.marker_array(stamp, markers), stamp)
