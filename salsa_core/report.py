"""Write what a replay produced: trajectories, loops.csv, a result bag, a plot, the map cloud, summary.json."""

from __future__ import annotations

import csv
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from salsa_core.config import PipelineConfig, dump_config
from salsa_core.figures import pyplot, save_figure
from salsa_core.geometry import invert_transform, rotation_angle
from salsa_core.io.markers import LineMarker
from salsa_core.io.pcd import write_pcd
from salsa_core.io.rosbag import BagWriter
from salsa_core.io.trajectory import StampedPose, write_kitti_poses, write_tum
from salsa_core.replay import ReplayRun
from salsa_core.types import LoopDecision, PointCloud

logger = logging.getLogger(__name__)

ACCEPTED_RGBA = (0.1, 0.9, 0.1, 1.0)
REJECTED_RGBA = (0.9, 0.2, 0.1, 0.6)


@dataclass(frozen=True)
class Frames:
    """Frame names written into the result bag (REP-105)."""

    map: str = "map"
    odom: str = "odom"
    sensor: str = "sensor"


def _stamped(stamps: np.ndarray, poses: np.ndarray) -> list[StampedPose]:
    return [StampedPose(float(t), T) for t, T in zip(stamps, poses)]


def write_trajectories(run: ReplayRun, out: Path) -> dict[str, Path]:
    """odometry.tum / corrected.tum and their KITTI twins (one line per scan); returns the paths."""
    corrected = run.corrected_trajectory()
    paths = {
        "odometry_tum": write_tum(out / "odometry.tum", _stamped(run.stamps, run.T_odom_sensor)),
        "corrected_tum": write_tum(out / "corrected.tum", _stamped(run.stamps, corrected)),
        "odometry_kitti": write_kitti_poses(out / "odometry.kitti", run.T_odom_sensor),
        "corrected_kitti": write_kitti_poses(out / "corrected.kitti", corrected),
    }
    return paths


LOOP_COLUMNS = [
    "query_id", "match_id", "query_stamp", "match_stamp", "rank", "descriptor_distance", "yaw_hint_rad",
    "accepted", "reason", "tx", "ty", "tz", "yaw_deg", "rotation_deg", "scores",
]


def write_map_pcd(run: ReplayRun, path: Path) -> Path:
    """The loop-corrected map cloud (``run.map_points``, map frame, metres) as a binary PCD of x y z."""
    stamp = float(run.stamps[-1]) if len(run.stamps) else 0.0
    return write_pcd(path, PointCloud(points=run.map_points.astype(np.float64), stamp=stamp, frame_id="map"))


def write_loops_csv(run: ReplayRun, path: Path) -> Path:
    """One row per verified candidate: ids, stamps, relative pose T_match_query, scores, verdict."""
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=LOOP_COLUMNS)
        writer.writeheader()
        for d in run.decisions:
            c = d.candidate
            T = d.T_match_query
            writer.writerow({
                "query_id": c.query_id,
                "match_id": c.match_id,
                "query_stamp": f"{run.keyframe_stamps.get(c.query_id, float('nan')):.6f}",
                "match_stamp": f"{run.keyframe_stamps.get(c.match_id, float('nan')):.6f}",
                "rank": c.rank,
                "descriptor_distance": f"{c.match.distance:.6g}",
                "yaw_hint_rad": "" if c.match.yaw_rad is None else f"{c.match.yaw_rad:.6g}",
                "accepted": int(d.accepted),
                "reason": d.reason,
                "tx": "" if T is None else f"{T[0, 3]:.4f}",
                "ty": "" if T is None else f"{T[1, 3]:.4f}",
                "tz": "" if T is None else f"{T[2, 3]:.4f}",
                "yaw_deg": "" if T is None else f"{np.degrees(np.arctan2(T[1, 0], T[0, 0])):.3f}",
                "rotation_deg": "" if T is None else f"{np.degrees(rotation_angle(T)):.3f}",
                "scores": json.dumps({k: round(float(v), 6) for k, v in d.scores.items()}),
            })
    return path


def _loop_segments(decisions: list[LoopDecision], poses: dict[int, np.ndarray], accepted: bool) -> tuple[np.ndarray, np.ndarray]:
    chosen = [d for d in decisions if d.accepted == accepted and d.candidate.query_id in poses and d.candidate.match_id in poses]
    a = np.array([poses[d.candidate.query_id][:3, 3] for d in chosen]).reshape(-1, 3)
    b = np.array([poses[d.candidate.match_id][:3, 3] for d in chosen]).reshape(-1, 3)
    return a, b


def write_result_bag(run: ReplayRun, path: Path, frames: Frames = Frames()) -> Path:
    """MCAP bag: ~/odometry (odom frame), ~/odometry_corrected (map frame) and /tf map->odom per
    scan; the final corrected ~/path of the replayed session's keyframes and the loop markers (to
    loaded sessions too) at the end."""
    with BagWriter(path, storage="mcap", overwrite=True) as bag:
        for stamp, T_odom, T_map in zip(run.stamps, run.T_odom_sensor, run.T_map_sensor_online):
            bag.write_odometry("/salsa/odometry", stamp, T_odom, frames.odom, frames.sensor)
            bag.write_odometry("/salsa/odometry_corrected", stamp, T_map, frames.map, frames.sensor)
            T_map_odom = T_map @ invert_transform(T_odom)
            bag.write_tf(stamp, T_map_odom, frames.map, frames.odom)
            bag.write_tf(stamp, T_odom, frames.odom, frames.sensor)
        if len(run.stamps):
            end = float(run.stamps[-1])
            ids = sorted(run.keyframe_odometry)  # the replayed session's, as the node's ~/path
            bag.write_path("/salsa/path", end, [run.keyframe_poses[i] for i in ids], frames.map)
            markers = []
            for marker_id, (accepted, rgba) in enumerate(((True, ACCEPTED_RGBA), (False, REJECTED_RGBA))):
                a, b = _loop_segments(run.decisions, run.keyframe_poses, accepted)
                if len(a):
                    ns = "accepted" if accepted else "rejected"
                    markers.append(LineMarker(ns, marker_id, a, b, rgba, frames.map, 0.2))
            if markers:
                bag.write_markers("/salsa/loop_closures", end, markers)
    return path


def plot_trajectory(run: ReplayRun, path: Path, reference: np.ndarray | None = None) -> Path:
    """Top view: odometry, corrected trajectory, optional reference, the keyframes of a loaded map
    (map frame) and the accepted loop edges (rejected candidates are in loops.csv and the result bag;
    drawn here they hide the rest)."""
    corrected = run.corrected_trajectory()
    fig, ax = pyplot().subplots(figsize=(8, 8))
    if reference is not None:
        ax.plot(reference[:, 0], reference[:, 1], color="0.6", lw=3, label="reference", zorder=1)
    map_ids = sorted(run.map_keyframe_ids)
    if map_ids:
        xy = np.array([run.keyframe_poses[i][:2, 3] for i in map_ids])
        ax.scatter(xy[:, 0], xy[:, 1], s=6, color="tab:purple", alpha=0.5, label=f"loaded map keyframes ({len(map_ids)})", zorder=2)
    ax.plot(run.T_odom_sensor[:, 0, 3], run.T_odom_sensor[:, 1, 3], color="tab:orange", lw=1.2, label="odometry (KISS-ICP)")
    ax.plot(corrected[:, 0, 3], corrected[:, 1, 3], color="tab:blue", lw=1.2, label="loop-corrected")
    a, b = _loop_segments(run.decisions, run.keyframe_poses, True)
    for i, (p, q) in enumerate(zip(a, b)):
        ax.plot([p[0], q[0]], [p[1], q[1]], color="tab:green", lw=1.2, label=f"accepted loop ({len(a)})" if i == 0 else None)
    ax.set_aspect("equal", adjustable="datalim")  # a square box whatever the drive's shape: a corridor is not squashed under its legend
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    rejected = sum(not d.accepted for d in run.decisions)
    ax.set_title(f"Trajectory before and after loop closure ({rejected} rejected candidates not drawn)")
    ax.legend(loc="best", fontsize=8)
    ax.grid(True, alpha=0.3)
    return save_figure(fig, path, dpi=120)


def _json_safe(value):
    """``value`` with every NaN or infinite float as None (JSON's null): JSON has no NaN, and
    strict parsers refuse the ``NaN`` that json.dumps writes (e.g. RPE over 100 m of a shorter drive)."""
    if isinstance(value, dict):
        return {key: _json_safe(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(item) for item in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def write_report(
    run: ReplayRun,
    out: Path,
    config: PipelineConfig,
    evaluation: dict | None = None,
    reference_xyz: np.ndarray | None = None,
    *,
    map_session: Path | None = None,
    saved_session: Path | None = None,
) -> dict:
    """Write every replay output into ``out`` and return the summary (also in summary.json).

    Args:
        map_session: the session file the pipeline loaded before the replay, if any.
        saved_session: where the session was saved after it, if it was.
    """
    out.mkdir(parents=True, exist_ok=True)
    dump_config(config, out / "config.yaml")
    files = {k: str(v) for k, v in write_trajectories(run, out).items()}
    files["loops_csv"] = str(write_loops_csv(run, out / "loops.csv"))
    files["result_bag"] = str(write_result_bag(run, out / "result_bag"))
    files["plot"] = str(plot_trajectory(run, out / "trajectory.png", reference_xyz))
    files["map_pcd"] = str(write_map_pcd(run, out / "map.pcd"))
    stats = run.stats
    scans = len(run.stamps)
    duration = float(run.stamps[-1] - run.stamps[0]) if scans > 1 else 0.0
    summary = {
        "scans": scans,
        "scans_skipped": len(run.skipped),
        "keyframes": len(run.keyframe_odometry),
        "map_session": None if map_session is None else str(map_session),
        "saved_session": None if saved_session is None else str(saved_session),
        "map_keyframes": len(run.map_keyframe_ids),
        "loops_to_map": run.loops_to_map,
        "descriptor": config.descriptor,
        "loops_accepted": sum(d.accepted for d in run.decisions),
        "loops_rejected": sum(not d.accepted for d in run.decisions),
        "wall_s": round(run.wall_s, 3),
        "ms_per_scan": round(1e3 * run.wall_s / max(scans, 1), 2),
        "realtime_factor": round(duration / run.wall_s, 3) if run.wall_s > 0 and duration > 0 else None,
        "stage_ms_median": {k: round(v, 2) for k, v in (stats.stage_ms if stats else {}).items()},
        "keyframes_dropped": stats.keyframes_dropped if stats else 0,
        "keyframes_as_seen": stats.keyframes_as_seen if stats else 0,
        "database_bytes_per_keyframe": round(stats.database_bytes_per_keyframe) if stats else 0,
        "stopped": run.stopped,
        "evaluation": evaluation,
        "files": files,
    }
    summary = _json_safe(summary)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False))
    logger.info("wrote results to %s", out)
    return summary
