"""Run the pipeline over a recorded sequence as fast as it goes, and keep what it reported."""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from salsa_core.eval.progress import progress_interval
from salsa_core.geometry import invert_transform
from salsa_core.map_cloud import MAP_VOXEL_SIZE_M
from salsa_core.odometry import OdometryError
from salsa_core.pipeline import LoopClosurePipeline, PipelineStats
from salsa_core.stopping import StopRequest
from salsa_core.types import LoopDecision, PointCloud

logger = logging.getLogger(__name__)


@dataclass
class ReplayRun:
    """Everything a replay produced.

    Attributes:
        stamps: (S,) pose stamps (s) of the scans odometry accepted (ScanResult.stamp).
        T_odom_sensor: (S, 4, 4) odometry pose per scan.
        T_map_sensor_online: (S, 4, 4) corrected pose as published at that scan.
        keyframe_of_scan: (S,) id of the latest keyframe at or before each scan (-1 before the first).
        keyframe_poses: final T_map_sensor per keyframe id, after the last optimisation (every
            session: also the keyframes of a session the pipeline loaded before the replay).
        keyframe_odometry: T_odom_sensor per keyframe id of the replayed session.
        keyframe_stamps: stamp per keyframe id (every session).
        decisions: every loop decision, in the order they completed.
        skipped: scans odometry could not use, with the reason.
        wall_s: wall-clock seconds for the whole replay.
        stats: the pipeline's counters and median stage latencies at the end.
        stopped: why the replay ended before the last cloud (a signal), None when it played all;
            everything above then covers the clouds before the stop.
        map_points: (M, 3) float32 loop-corrected map cloud, map frame, metres: every keyframe's
            points after the last optimisation, one per map voxel (salsa_core.map_cloud).
    """

    stamps: np.ndarray
    T_odom_sensor: np.ndarray
    T_map_sensor_online: np.ndarray
    keyframe_of_scan: np.ndarray
    keyframe_poses: dict[int, np.ndarray]
    keyframe_odometry: dict[int, np.ndarray]
    keyframe_stamps: dict[int, float]
    decisions: list[LoopDecision]
    skipped: list[tuple[float, str]] = field(default_factory=list)
    wall_s: float = 0.0
    stats: PipelineStats | None = None
    stopped: str | None = None
    map_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.float32))

    @property
    def map_keyframe_ids(self) -> set[int]:
        """Keyframes of the sessions loaded before the replay (``LoopClosurePipeline.load``): those
        without odometry in this run."""
        return set(self.keyframe_stamps) - set(self.keyframe_odometry)

    @property
    def loops_to_map(self) -> int:
        """Accepted loops from the replayed session to a keyframe of a loaded session."""
        map_ids = self.map_keyframe_ids
        return sum(d.accepted and d.candidate.match_id in map_ids for d in self.decisions)

    def corrected_trajectory(self) -> np.ndarray:
        """(S, 4, 4) final T_map_sensor per scan: each scan's odometry re-anchored on its latest
        keyframe's optimised pose (offline, after all loops)."""
        out = np.array(self.T_odom_sensor, copy=True)
        for i, kf in enumerate(self.keyframe_of_scan):
            if kf >= 0 and kf in self.keyframe_poses:
                out[i] = self.keyframe_poses[kf] @ invert_transform(self.keyframe_odometry[kf]) @ self.T_odom_sensor[i]
        return out


def replay(
    pipeline: LoopClosurePipeline,
    clouds: Iterable[PointCloud],
    total: int | None = None,
    progress: bool = True,
    stop: StopRequest | None = None,
    map_voxel_size_m: float = MAP_VOXEL_SIZE_M,
) -> ReplayRun:
    """Feed ``clouds`` to ``pipeline`` in order; returns the run (the pipeline is flushed, not closed),
    with the loop-corrected map cloud thinned to ``map_voxel_size_m`` (m).

    ``stop`` is asked before each cloud: once it names a reason, the replay ends there, the
    keyframes already queued are still described, verified and optimised, and the run says why.
    """
    stamps, odom, online, kf_of_scan = [], [], [], []
    decisions: list[LoopDecision] = []
    skipped: list[tuple[float, str]] = []
    latest_kf = -1
    t_start = time.perf_counter()
    bar = tqdm(clouds, total=total, unit="scan", disable=not progress, desc="replay", mininterval=progress_interval())
    stopped = None
    for cloud in bar:
        stopped = stop.reason() if stop is not None else None
        if stopped is not None:
            logger.warning("replay stopped (%s) after %d scans; finishing the keyframes already queued", stopped, len(stamps))
            break
        try:
            result = pipeline.process_scan(cloud.points, cloud.times, cloud.stamp)
        except OdometryError as error:
            skipped.append((cloud.stamp, str(error)))
            logger.warning("scan at %.3f s skipped: %s", cloud.stamp, error)
            continue
        if result.keyframe_id is not None:
            latest_kf = result.keyframe_id
        stamps.append(result.stamp)
        odom.append(result.T_odom_sensor)
        online.append(result.T_map_sensor)
        kf_of_scan.append(latest_kf)
        decisions.extend(result.loops)
        if result.accepted_loops:
            bar.set_postfix(loops=sum(d.accepted for d in decisions))
    bar.close()
    pipeline.flush()
    decisions.extend(pipeline.drain_decisions())
    wall = time.perf_counter() - t_start
    with_odometry = pipeline.odometry_keyframe_poses()
    return ReplayRun(
        stamps=np.asarray(stamps, dtype=np.float64),
        T_odom_sensor=np.asarray(odom).reshape(-1, 4, 4),
        T_map_sensor_online=np.asarray(online).reshape(-1, 4, 4),
        keyframe_of_scan=np.asarray(kf_of_scan, dtype=np.int64),
        keyframe_poses=pipeline.corrected_keyframe_poses(),
        keyframe_odometry=with_odometry,
        keyframe_stamps=pipeline.keyframe_stamps(),
        decisions=decisions,
        skipped=skipped,
        wall_s=wall,
        stats=pipeline.stats(),
        stopped=stopped,
        map_points=pipeline.map_cloud(map_voxel_size_m),
    )
