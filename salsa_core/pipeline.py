"""LoopClosurePipeline: the only place that knows the order of the stages.

scan -> KISS-ICP odometry -> keyframe gate -> (worker) descriptor -> database retrieval ->
verification -> pose graph -> corrected keyframe poses and map->odom.

The odometry runs on the caller's thread; keyframe work runs inline (``threaded=False``) or on a
worker thread behind a bounded queue (``threaded=True``), so a slow keyframe never stalls odometry.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from salsa_core.config import PipelineConfig
from salsa_core.database import DescriptorDatabase
from salsa_core.factories import make_extractor, make_verifier
from salsa_core.geometry import invert_transform
from salsa_core.keyframes import KeyframeSelector
from salsa_core.odometry import KissOdometry
from salsa_core.pose_graph import PoseGraph
from salsa_core.session import SessionData, read_session, write_session
from salsa_core.types import Keyframe, LoopDecision, ScanResult

logger = logging.getLogger(__name__)

STAGES = ("odometry", "descriptor", "retrieval", "verification", "optimization")


@dataclass(frozen=True)
class PipelineStats:
    """Counters and latencies for diagnostics.

    Attributes:
        scans: scans processed by odometry.
        keyframes: keyframes in the pose graph (all sessions).
        queue_depth: keyframes waiting for the worker.
        keyframes_dropped: keyframes dropped because the worker queue was full.
        loops_accepted / loops_rejected: verification outcomes so far.
        stage_ms: median latency per stage over the last 100 calls (ms).
        database_bytes_per_keyframe: descriptor database memory per entry (B; the keyframes'
            points for verification are held beside it and not counted).
    """

    scans: int
    keyframes: int
    queue_depth: int
    keyframes_dropped: int
    loops_accepted: int
    loops_rejected: int
    stage_ms: dict[str, float] = field(default_factory=dict)
    database_bytes_per_keyframe: float = 0.0


@dataclass
class _KeyframeJob:
    keyframe: Keyframe
    scan_points: np.ndarray


class LoopClosurePipeline:
    """Feed scans one at a time; get odometry, keyframes, loop decisions and corrected poses."""

    def __init__(self, config: PipelineConfig | None = None, extractor=None, verifier=None):
        """
        Args:
            config: the effective configuration (defaults when None).
            extractor: overrides the descriptor extractor chosen by ``config.descriptor``
                (anything with ``compute(points (N, 3)) -> PlaceDescriptor``).
            verifier: overrides the verifier chosen by ``config.descriptor``.
        """
        self.config = config or PipelineConfig()
        self._extractor = extractor or make_extractor(self.config)
        self._verifier = verifier or make_verifier(self.config)
        self._lock = threading.RLock()
        self._latency = {stage: deque(maxlen=100) for stage in STAGES}
        self._worker: threading.Thread | None = None
        self._queue: queue.Queue[_KeyframeJob | None] = queue.Queue(maxsize=self.config.queue_size)
        self._init_state()
        if self.config.threaded:
            self._worker = threading.Thread(target=self._work, name="salsa-keyframes", daemon=True)
            self._worker.start()

    def _init_state(self) -> None:
        self._odometry = KissOdometry(self.config.odometry)
        self._selector = KeyframeSelector(self.config.keyframes)
        self._database = DescriptorDatabase(self.config.database)
        self._graph = PoseGraph(self.config.pose_graph)
        self._keyframes: dict[int, Keyframe] = {}
        self._next_id = 0
        self._session = 0
        self._T_map_odom = np.eye(4)
        self._pending: list[LoopDecision] = []
        self._scans = 0
        self._dropped = 0
        self._accepted = 0
        self._rejected = 0
        self._last_drop_warning = -np.inf

    # --- the caller's thread -------------------------------------------------------------

    def process_scan(self, points: np.ndarray, times: np.ndarray | None, stamp: float) -> ScanResult:
        """Run odometry on one sweep and, if it makes a keyframe, the keyframe stages.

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
        """
        t0 = time.perf_counter()
        odometry = self._odometry.register(points, times)
        self._record("odometry", t0)
        self._scans += 1
        T_odom_sensor = odometry.T_odom_sensor
        if self.config.stamp_reference == "sweep_start":
            stamp = stamp + odometry.time_offset_s  # the pose (and deskewed points) hold at the latest point
        keyframe_id = None
        if self._selector.should_add(stamp, T_odom_sensor).add:
            keyframe_id = self._next_id
            self._next_id += 1
            keyframe = self._selector.make_keyframe(keyframe_id, stamp, T_odom_sensor, odometry.points, session=self._session)
            self._submit(_KeyframeJob(keyframe, odometry.points))
        with self._lock:
            T_map_odom = self._T_map_odom.copy()
        return ScanResult(
            stamp=stamp,
            T_odom_sensor=T_odom_sensor,
            T_map_odom=T_map_odom,
            T_map_sensor=T_map_odom @ T_odom_sensor,
            keyframe_id=keyframe_id,
            loops=self.drain_decisions(),
        )

    def _submit(self, job: _KeyframeJob) -> None:
        if self._worker is None:
            self._process_keyframe(job)
            return
        if self.config.queue_full == "wait":
            self._queue.put(job)
            return
        try:
            self._queue.put_nowait(job)
        except queue.Full:
            self._dropped += 1
            now = time.monotonic()
            if now - self._last_drop_warning > 5.0:
                self._last_drop_warning = now
                logger.warning(
                    "keyframe worker is behind (queue of %d full): dropped keyframe %d, %d dropped so far; "
                    "raise queue_size or keyframes.min_distance_m",
                    self.config.queue_size, job.keyframe.id, self._dropped,
                )

    # --- keyframe stages (worker thread or inline) ---------------------------------------

    def _work(self) -> None:
        while True:
            job = self._queue.get()
            try:
                if job is None:
                    return
                self._process_keyframe(job)
            except Exception:
                logger.exception("keyframe %d failed; the pipeline goes on without it", job.keyframe.id)
            finally:
                self._queue.task_done()

    def _process_keyframe(self, job: _KeyframeJob) -> None:
        keyframe = job.keyframe
        t0 = time.perf_counter()
        keyframe.descriptor = self._extractor.compute(job.scan_points)
        self._record("descriptor", t0)

        t0 = time.perf_counter()
        candidates = self._database.query(keyframe.id, keyframe.stamp, keyframe.descriptor, keyframe.session)
        self._record("retrieval", t0)

        with self._lock:
            self._graph.add_keyframe(keyframe.id, keyframe.T_odom_sensor, session=keyframe.session)
            self._keyframes[keyframe.id] = keyframe
            estimates = self._estimates()

        decisions: list[LoopDecision] = []
        if candidates:
            t0 = time.perf_counter()
            pairs = [(self._keyframes[c.match_id], c) for c in candidates]
            predicted = [self._predicted_relative(estimates, c.match_id, keyframe) for c in candidates]
            decisions = self._verifier.verify(keyframe, pairs, predicted)
            self._record("verification", t0)

        t0 = time.perf_counter()
        with self._lock:
            best = next((d for d in decisions if d.accepted), None)
            if best is not None:
                self._graph.add_loop(
                    best.candidate.query_id, best.candidate.match_id, best.T_match_query,
                    query_session=keyframe.session, match_session=self._keyframes[best.candidate.match_id].session,
                )
            self._graph.optimize()
            self._T_map_odom = self._graph.T_map_odom
            self._accepted += sum(d.accepted for d in decisions)
            self._rejected += sum(not d.accepted for d in decisions)
            self._pending.extend(decisions)
        self._record("optimization", t0)
        self._database.add(keyframe.id, keyframe.stamp, keyframe.descriptor, keyframe.session)
        if best is not None:
            logger.info(
                "loop closed: keyframe %d -> %d (%s)",
                keyframe.id, best.candidate.match_id,
                ", ".join(f"{k}={v:.3g}" for k, v in best.scores.items()),
            )

    def _predicted_relative(self, estimates: dict[int, np.ndarray], match_id: int, query: Keyframe) -> np.ndarray | None:
        """T_match_query implied by the current estimate (None across sessions: no odometry link)."""
        match = self._keyframes[match_id]
        if match.session != query.session or match_id not in estimates or query.id not in estimates:
            return None
        return invert_transform(estimates[match_id]) @ estimates[query.id]

    def _estimates(self) -> dict[int, np.ndarray]:
        """T_map_sensor per keyframe id over every session (ids are unique across sessions)."""
        sessions = {kf.session for kf in self._keyframes.values()}
        return {i: T for s in sorted(sessions) for i, T in self._graph.estimates(s).items()}

    def _record(self, stage: str, t0: float) -> None:
        self._latency[stage].append((time.perf_counter() - t0) * 1e3)

    # --- queries -------------------------------------------------------------------------

    def drain_decisions(self) -> tuple[LoopDecision, ...]:
        """Loop decisions completed since the last call (each is returned once)."""
        with self._lock:
            decisions, self._pending = tuple(self._pending), []
        return decisions

    def flush(self) -> None:
        """Block until every queued keyframe has been processed (no-op when inline)."""
        if self._worker is not None:
            self._queue.join()

    def corrected_keyframe_poses(self) -> dict[int, np.ndarray]:
        """T_map_sensor (4, 4) per keyframe id after the latest optimisation."""
        with self._lock:
            return self._estimates()

    def odometry_keyframe_poses(self) -> dict[int, np.ndarray]:
        """T_odom_sensor (4, 4) per keyframe id of the live session."""
        with self._lock:
            return {k: kf.T_odom_sensor.copy() for k, kf in self._keyframes.items() if kf.session == self._session}

    def keyframe_stamps(self) -> dict[int, float]:
        with self._lock:
            return {k: kf.stamp for k, kf in self._keyframes.items()}

    @property
    def T_map_odom(self) -> np.ndarray:
        with self._lock:
            return self._T_map_odom.copy()

    def stats(self) -> PipelineStats:
        return PipelineStats(
            scans=self._scans,
            keyframes=len(self._keyframes),
            queue_depth=self._queue.qsize(),
            keyframes_dropped=self._dropped,
            loops_accepted=self._accepted,
            loops_rejected=self._rejected,
            stage_ms={s: float(np.median(v)) for s, v in self._latency.items() if v},
            database_bytes_per_keyframe=self._database.bytes_per_keyframe(),
        )

    # --- lifecycle -----------------------------------------------------------------------

    def save(self, path) -> None:
        """Write the session (keyframes, descriptors, pose graph) to one file, atomically."""
        self.flush()
        with self._lock:
            write_session(path, SessionData(list(self._keyframes.values()), self._database, self._graph.to_state()))

    @classmethod
    def load(cls, path, config: PipelineConfig | None = None, **kwargs) -> LoopClosurePipeline:
        """A pipeline whose database and graph hold a saved session; new scans form a new session
        that closes loops against it (multi-session relocalisation)."""
        pipeline = cls(config, **kwargs)
        pipeline._restore(read_session(path, pipeline.config.database))
        return pipeline

    def _restore(self, data: SessionData) -> None:
        with self._lock:
            self._graph = PoseGraph.from_state(self.config.pose_graph, data.graph)
            self._database = data.database
            self._keyframes = {kf.id: kf for kf in data.keyframes}
            self._session = 1 + max((kf.session for kf in data.keyframes), default=-1)
            self._next_id = 1 + max((kf.id for kf in data.keyframes), default=-1)

    def reset(self) -> None:
        """Forget everything: odometry, keyframes, database and pose graph."""
        self.flush()
        with self._lock:
            self._init_state()

    def close(self) -> None:
        """Finish queued keyframes and stop the worker thread."""
        if self._worker is not None:
            self._queue.put(None)
            self._worker.join()
            self._worker = None

    def __enter__(self) -> LoopClosurePipeline:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
