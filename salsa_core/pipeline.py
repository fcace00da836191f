"""LoopClosurePipeline: the only place that knows the order of the stages.

scan -> KISS-ICP odometry -> keyframe gate -> (worker) descriptor -> database retrieval ->
verification -> pose graph -> corrected keyframe poses and map->odom.

The odometry and the keyframe gate run on the caller's thread; the keyframe stages live in a
KeyframeBackend (salsa_core.keyframe_backend) that runs where ``config.worker`` says
(salsa_core.keyframe_runner): ``inline`` in ``process_scan``, on a worker ``thread`` or in a worker
``process`` behind a bounded queue, so a slow keyframe never stalls odometry. KISS-ICP keeps the GIL
while it registers, so only the ``process`` worker lets odometry and keyframe work run side by side.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from salsa_core.config import PipelineConfig
from salsa_core.geometry import as_transform, invert_transform
from salsa_core.keyframe_backend import KEYFRAME_STAGES, LATENCY_WINDOW, KeyframeJob
from salsa_core.keyframe_runner import KeyframeWorkerError, make_runner
from salsa_core.keyframes import KeyframeSelector
from salsa_core.map_cloud import MAP_VOXEL_SIZE_M
from salsa_core.odometry import KissOdometry
from salsa_core.scan_window import RecentScans
from salsa_core.session import SessionData, read_session
from salsa_core.types import LoopDecision, ScanResult

logger = logging.getLogger(__name__)

STAGES = ("odometry", *KEYFRAME_STAGES)

__all__ = ["STAGES", "KeyframeWorkerError", "LoopClosurePipeline", "PipelineStats"]


@dataclass(frozen=True)
class PipelineStats:
    """Counters and latencies for diagnostics.

    Attributes:
        scans: scans processed by odometry.
        keyframes: keyframes in the pose graph (all sessions).
        queue_depth: keyframes waiting for the worker (not counting the one it works on).
        keyframes_dropped: keyframes dropped because the worker queue was full.
        keyframes_as_seen: keyframes described without their turned query views because the worker
            was behind (``shed_turned_views_at``).
        loops_accepted / loops_rejected: loops added to the pose graph / candidates rejected (by
            any gate, ``icp_gates.max_accepted`` included) so far.
        stage_ms: median latency per stage over the last 100 calls (ms).
        database_bytes_per_keyframe: descriptor database memory per entry (B; the keyframes'
            points for verification are held beside it and not counted).
        worker_error: why the keyframe worker process stopped for good ('' while it runs); the
            other figures are then those it reported last.
    """

    scans: int
    keyframes: int
    queue_depth: int
    keyframes_dropped: int
    keyframes_as_seen: int
    loops_accepted: int
    loops_rejected: int
    stage_ms: dict[str, float] = field(default_factory=dict)
    database_bytes_per_keyframe: float = 0.0
    worker_error: str = ""


class LoopClosurePipeline:
    """Feed scans one at a time; get odometry, keyframes, loop decisions and corrected poses.

    With ``config.worker == "process"`` the query methods (poses, stamps, save) are requests to the
    worker process answered after every keyframe queued before them; ``stats``, ``T_map_odom`` and
    ``drain_decisions`` are answered at once from what the worker reported last. A dead worker
    process makes the next request raise ``KeyframeWorkerError``, and the next scan too when
    ``queue_full`` is ``wait``; with ``drop`` (live) odometry goes on with the last map correction
    and every keyframe is dropped (``stats().worker_error`` says why).
    """

    def __init__(self, config: PipelineConfig | None = None, extractor=None, verifier=None):
        """
        Args:
            config: the effective configuration (defaults when None).
            extractor: overrides the descriptor extractor chosen by ``config.descriptor``
                (anything with ``compute(points (N, 3)) -> PlaceDescriptor``; picklable, of a
                module-level class, for the process worker).
            verifier: overrides the verifier chosen by ``config.descriptor``.
        """
        self.config = config or PipelineConfig()
        self._lock = threading.RLock()
        self._runner = make_runner(self.config, extractor, verifier)
        self._init_state()

    def _init_state(self) -> None:
        """The caller-side state: odometry, keyframe gate, ids, session and counters."""
        self._odometry = KissOdometry(self.config.odometry)
        self._selector = KeyframeSelector(self.config.keyframes)
        self._recent_scans = RecentScans(self.config.keyframes.accumulate_scans)
        self._odometry_ms: deque[float] = deque(maxlen=LATENCY_WINDOW)
        self._next_id = 0
        self._session = 0
        self._scans = 0
        self._dropped = 0
        self._last_drop_warning = -np.inf
        self._last_shed_note = -np.inf

    # --- the caller's thread -------------------------------------------------------------

    def process_scan(self, points: np.ndarray, times: np.ndarray | None, stamp: float) -> ScanResult:
        """Run odometry on one sweep and, if it makes a keyframe, hand it to the keyframe stages.

        Args:
            points: (N, 3) float64 sensor-frame points (m), raw (not deskewed).
            times: (N,) float64 per-point times (s, relative to the earliest point) or None.
            stamp: sweep stamp (s): the time of the latest point, or of the earliest one when
                ``config.stamp_reference`` is ``"sweep_start"``.

        Returns:
            ScanResult with the odometry and corrected poses; ``loops`` holds every decision
            completed since the previous call. Its stamp is the time the poses hold at (KISS-ICP
            expresses the pose and the deskewed points at the latest point of the sweep).

        Raises:
            salsa_core.odometry.OdometryError: the scan cannot be registered (skip it).
            KeyframeWorkerError: the keyframe worker process died, and ``queue_full`` is ``wait``.
        """
        t0 = time.perf_counter()
        odometry = self._odometry.register(points, times)
        self._odometry_ms.append((time.perf_counter() - t0) * 1e3)
        self._scans += 1
        T_odom_sensor = odometry.T_odom_sensor
        self._recent_scans.add(T_odom_sensor, odometry.points)
        if self.config.stamp_reference == "sweep_start":
            stamp = stamp + odometry.time_offset_s  # the pose (and deskewed points) hold at the latest point
        worker_error = self._runner.error
        if worker_error is not None and self.config.queue_full == "wait":
            raise worker_error
        keyframe_id = None
        if self._selector.should_add(stamp, T_odom_sensor).add:
            keyframe_id = self._next_id
            self._next_id += 1
            points = self._recent_scans.merged()
            keyframe = self._selector.make_keyframe(keyframe_id, stamp, T_odom_sensor, points, session=self._session)
            self._submit(KeyframeJob(keyframe, points))
        T_map_odom = self.T_map_odom
        return ScanResult(
            stamp=stamp,
            T_odom_sensor=T_odom_sensor,
            T_map_odom=T_map_odom,
            T_map_sensor=T_map_odom @ T_odom_sensor,
            keyframe_id=keyframe_id,
            loops=self.drain_decisions(),
        )

    def _submit(self, job: KeyframeJob) -> None:
        config = self.config
        sheds = config.queue_full == "drop" and config.shed_turned_views_at > 0 and config.descriptor == "salsa" and config.salsa.num_turned_views > 0
        depth = self._runner.queue_depth()
        job.as_seen_only = sheds and depth >= config.shed_turned_views_at
        if job.as_seen_only and time.monotonic() - self._last_shed_note > 5.0:
            self._last_shed_note = time.monotonic()
            logger.info(
                "keyframe worker is behind (%d keyframes waiting): keyframe %d is described without its turned query views "
                "(shed_turned_views_at %d)", depth, job.keyframe.id, config.shed_turned_views_at,
            )
        try:
            if self._runner.submit(job, block=config.queue_full == "wait"):
                return
        except KeyframeWorkerError as error:
            if config.queue_full == "wait":
                raise
            self._drop(job, f"the keyframe worker has stopped ({error})", "odometry goes on with the last map correction")
            return
        self._drop(job, f"keyframe worker is behind (queue of {config.queue_size} full)", "raise queue_size or keyframes.min_distance_m")

    def _drop(self, job: KeyframeJob, reason: str, advice: str) -> None:
        """Count a keyframe the worker did not take, with a warning at most every 5 s."""
        self._dropped += 1
        now = time.monotonic()
        if now - self._last_drop_warning > 5.0:
            self._last_drop_warning = now
            logger.warning("%s: dropped keyframe %d, %d dropped so far; %s", reason, job.keyframe.id, self._dropped, advice)

    # --- queries -------------------------------------------------------------------------

    def drain_decisions(self) -> tuple[LoopDecision, ...]:
        """Loop decisions completed since the last call (each is returned once)."""
        return self._runner.take_decisions()

    def flush(self) -> None:
        """Block until every queued keyframe has been processed (no-op when inline)."""
        self._runner.flush()

    def corrected_keyframe_poses(self) -> dict[int, np.ndarray]:
        """T_map_sensor (4, 4) per keyframe id after the latest optimisation."""
        return self._runner.call("corrected_keyframe_poses")

    def odometry_keyframe_poses(self) -> dict[int, np.ndarray]:
        """T_odom_sensor (4, 4) per keyframe id of the live session."""
        return self._runner.call("odometry_keyframe_poses", self._session)

    def keyframe_stamps(self) -> dict[int, float]:
        """Stamp (s) per keyframe id, every session."""
        return self._runner.call("keyframe_stamps")

    def map_cloud(self, voxel_size_m: float = MAP_VOXEL_SIZE_M) -> np.ndarray:
        """(M, 3) float32 points of every keyframe in the map frame (m), after the latest optimisation
        of the keyframes submitted so far, one per voxel of ``voxel_size_m`` (m; see salsa_core.map_cloud)."""
        return self._runner.call("map_cloud", voxel_size_m)

    @property
    def T_map_odom(self) -> np.ndarray:
        """(4, 4) map->odom correction after the latest optimisation."""
        return self._runner.summary().T_map_odom.copy()

    def stats(self) -> PipelineStats:
        backend = self._runner.summary()
        stage_ms = {"odometry": float(np.median(self._odometry_ms))} if self._odometry_ms else {}
        stage_ms.update(backend.stage_ms)
        return PipelineStats(
            scans=self._scans,
            keyframes=backend.keyframes,
            queue_depth=self._runner.queue_depth(),
            keyframes_dropped=self._dropped,
            keyframes_as_seen=backend.keyframes_as_seen,
            loops_accepted=backend.loops_accepted,
            loops_rejected=backend.loops_rejected,
            stage_ms=stage_ms,
            database_bytes_per_keyframe=backend.database_bytes_per_keyframe,
            worker_error=str(self._runner.error or ""),
        )

    # --- lifecycle -----------------------------------------------------------------------

    def save(self, path) -> None:
        """Write the session (keyframes, descriptors, pose graph) to one file, atomically, once
        every queued keyframe is processed."""
        self.flush()
        self._runner.call("save", path)

    @classmethod
    def load(cls, path, config: PipelineConfig | None = None, **kwargs) -> LoopClosurePipeline:
        """A pipeline whose database and graph hold a saved session; new scans form a new session
        that closes loops against it (multi-session relocalisation)."""
        pipeline = cls(config, **kwargs)
        try:
            pipeline._restore(read_session(path, pipeline.config.retrieval_database()))
        except BaseException:
            pipeline.close()
            raise
        return pipeline

    def set_initial_pose(self, T_map_sensor: np.ndarray) -> None:
        """Say where the sensor is in the map frame of a loaded map, as an operator's initial pose
        does: (4, 4) ``T_map_sensor`` at the latest scan's pose (before the first scan, at the first
        one's). Until a loop joins the live session to the map, its loops to the map are checked
        against this placement (``icp_gates.max_correction_m`` / ``_deg``, ``max_predicted_distance_m``),
        so look-alike places far from it are refused, and ``T_map_odom`` is the placement at once.
        The joining loop, confirmed as usual, then places the session by itself.

        Raises:
            salsa_core.pose_graph.PoseGraphError: a loop has already joined the live session to the
                map, or no map is loaded and the live session defines the map frame since its first
                keyframe.
            ValueError: the pose is not rigid.
        """
        T_map_odom = as_transform(T_map_sensor, "T_map_sensor") @ invert_transform(self._odometry.T_odom_sensor)
        self._runner.call("place_session", self._session, T_map_odom)

    def _restore(self, data: SessionData) -> None:
        with self._lock:
            self._runner.call("restore", data)
            self._session = 1 + max((kf.session for kf in data.keyframes), default=-1)
            self._next_id = 1 + max((kf.id for kf in data.keyframes), default=-1)

    def reset(self) -> None:
        """Forget everything: odometry, keyframes, database and pose graph."""
        self.flush()
        with self._lock:
            self._runner.call("reset")
            self._runner.take_decisions()
            self._init_state()

    def close(self) -> None:
        """Finish queued keyframes and stop the worker thread or process."""
        self._runner.close()

    def __enter__(self) -> LoopClosurePipeline:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
