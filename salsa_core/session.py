"""A saved mapping session: keyframes, their descriptors (the database) and the pose graph, in one
file (salsa_core.io.array_file, written atomically, checked on read)."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from salsa_core.config.database import DatabaseConfig
from salsa_core.database import DatabaseFileError, DescriptorDatabase
from salsa_core.io.array_file import ArrayFileError, ArrayFileFormat, pack_list, read_array_file, unpack_list, write_array_file
from salsa_core.pose_graph import PoseGraphState
from salsa_core.types import Keyframe

logger = logging.getLogger(__name__)


class SessionFileError(ArrayFileError):
    """A session file is missing, truncated, corrupt, of another kind or inconsistent."""


SESSION_FORMAT = ArrayFileFormat(b"SALSASES", 1, "session", SessionFileError)


@dataclass
class SessionData:
    """What a session file holds.

    Attributes:
        keyframes: every keyframe (points (M, 3) float32 sensor frame, odometry pose, stamp,
            session index), with its descriptor attached.
        database: the descriptor database of those keyframes.
        graph: the pose graph state (PoseGraph.to_state()).
    """

    keyframes: list[Keyframe]
    database: DescriptorDatabase
    graph: PoseGraphState


def write_session(path: str | Path, data: SessionData) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    keyframes = data.keyframes
    db_arrays, db_meta = data.database.to_arrays()
    arrays: dict[str, np.ndarray] = {f"database.{k}": v for k, v in db_arrays.items()}
    arrays.update({f"graph.{k}": np.asarray(v) for k, v in data.graph.items()})
    arrays["keyframes.id"] = np.array([kf.id for kf in keyframes], dtype=np.int64)
    arrays["keyframes.stamp"] = np.array([kf.stamp for kf in keyframes], dtype=np.float64)
    arrays["keyframes.session"] = np.array([kf.session for kf in keyframes], dtype=np.int64)
    arrays["keyframes.T_odom_sensor"] = np.array([kf.T_odom_sensor for kf in keyframes], dtype=np.float64).reshape(-1, 4, 4)
    layout = "stacked"
    if keyframes:
        layout, point_arrays = pack_list("keyframes.points", [np.asarray(kf.points, dtype=np.float32) for kf in keyframes])
        arrays.update(point_arrays)
    header = {"format": "salsa_ros.session", "count": len(keyframes), "points_layout": layout, "database": db_meta}
    path = write_array_file(path, SESSION_FORMAT, header, arrays)
    logger.info("saved a session of %d keyframes (%.1f MB) to %s", len(keyframes), path.stat().st_size / 1e6, path)
    return path


def read_session(path: str | Path, database_config: DatabaseConfig | None = None) -> SessionData:
    """Read a file written by ``write_session``.

    Args:
        database_config: query settings for the loaded database (None: the saved ones).

    Raises:
        SessionFileError: the file is unreadable, of another kind, truncated, corrupt or
            inconsistent.
    """
    path = Path(path)
    header, arrays = read_array_file(path, SESSION_FORMAT)
    try:
        count = int(header["count"])
        database = DescriptorDatabase.from_arrays(
            {k.removeprefix("database."): v for k, v in arrays.items() if k.startswith("database.")},
            header["database"],
            database_config,
        )
        graph = {k.removeprefix("graph."): v for k, v in arrays.items() if k.startswith("graph.")}
        points = unpack_list("keyframes.points", header["points_layout"], arrays, count) if count else []
        keyframes = [
            Keyframe(
                id=int(arrays["keyframes.id"][i]),
                stamp=float(arrays["keyframes.stamp"][i]),
                T_odom_sensor=np.array(arrays["keyframes.T_odom_sensor"][i]),
                points=points[i],
                descriptor=database.descriptor(int(arrays["keyframes.id"][i])),
                session=int(arrays["keyframes.session"][i]),
            )
            for i in range(count)
        ]
        _check_same_keyframes(keyframes, graph, database)
    except (KeyError, TypeError, ValueError, IndexError, DatabaseFileError) as error:
        raise SessionFileError(f"{path} is not a consistent session file ({type(error).__name__}: {error})") from None
    logger.info("loaded a session of %d keyframes from %s", count, path)
    return SessionData(keyframes=keyframes, database=database, graph=graph)  # type: ignore[arg-type]


def _check_same_keyframes(keyframes: list[Keyframe], graph: dict[str, np.ndarray], database: DescriptorDatabase) -> None:
    """Raise ValueError unless the keyframe table, the pose graph and the database hold the same
    keyframes (ids unique, each in the same session with the same odometry pose)."""
    table = {kf.id: (kf.session, kf.T_odom_sensor) for kf in keyframes}
    in_graph = dict(zip(np.asarray(graph["keyframe_ids"]).tolist(), zip(np.asarray(graph["keyframe_sessions"]).tolist(), graph["T_odom_sensor"])))
    if len(table) != len(keyframes) or table.keys() != in_graph.keys() or len(database) != len(table):
        raise ValueError(
            f"{len(keyframes)} keyframes ({len(table)} ids), {len(in_graph)} in the pose graph and {len(database)} in the "
            "database: they must be the same keyframes; the file was not written by write_session"
        )
    for keyframe_id, (session, T_odom_sensor) in table.items():
        graph_session, graph_T = in_graph[keyframe_id]
        if session != graph_session or not np.array_equal(T_odom_sensor, graph_T):
            raise ValueError(f"keyframe {keyframe_id} has another session or odometry pose in the pose graph than in the keyframe table")
