"""The keyframe stages of the pipeline in one object: descriptor -> database retrieval ->
verification -> pose graph. ``LoopClosurePipeline`` keeps odometry and keyframe selection on the
caller's thread and hands each keyframe to a ``KeyframeBackend`` through a runner
(salsa_core.keyframe_runner): inline, on a worker thread, or in a worker process.

Every method is safe to call from another thread than the one running ``process`` (one re-entrant
lock guards the state); none of them is called concurrently with itself by the runners.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from salsa_core.config import PipelineConfig
from salsa_core.database import DescriptorDatabase
from salsa_core.factories import make_extractor, make_verifier
from salsa_core.map_cloud import merge_keyframe_clouds
from salsa_core.pose_graph import PoseGraph
from salsa_core.session import SessionData, write_session
from salsa_core.types import Keyframe, LoopDecision, PlaceDescriptor
from salsa_core.verification.loop_acceptance import LoopAcceptance

logger = logging.getLogger(__name__)

KEYFRAME_STAGES = ("descriptor", "retrieval", "verification", "optimization")
LATENCY_WINDOW = 100
"""Calls per stage over which the median latency is taken."""


@dataclass
class KeyframeJob:
    """One keyframe for the backend.

    Attributes:
        keyframe: the keyframe (its descriptor still None), odometry pose T_odom_sensor (4, 4).
        scan_points: (N, 3) float64 deskewed sensor-frame points (m) the descriptor is computed on:
            the keyframe's scan, merged with the ones before it when ``keyframes.accumulate_scans`` > 1.
        as_seen_only: describe the scan as seen only, without the extractor's turned query views,
            if it has them (SALSA; see ``PipelineConfig.shed_turned_views_at``).
    """

    keyframe: Keyframe
    scan_points: np.ndarray
    as_seen_only: bool = False


@runtime_checkable
class AsSeenExtractor(Protocol):
    """An extractor that can leave out its turned query views (SALSA's ``DescriptorExtractor``)."""

    def compute_as_seen(self, points: np.ndarray) -> PlaceDescriptor:
        """The descriptor of the scan as seen only ((N, 3) sensor-frame points, m)."""


@dataclass(frozen=True)
class BackendSummary:
    """The backend's counters after its latest keyframe (cheap to copy between processes).

    Attributes:
        keyframes: keyframes in the pose graph (all sessions).
        loops_accepted / loops_rejected: loops added to the pose graph / candidates rejected (by
            any gate, ``icp_gates.max_accepted`` included) so far.
        keyframes_as_seen: keyframes described without their turned query views, the worker being
            behind (``KeyframeJob.as_seen_only``).
        stage_ms: median latency (ms) per keyframe stage over the last LATENCY_WINDOW calls.
        database_bytes_per_keyframe: descriptor database memory per entry (B).
        T_map_odom: (4, 4) float64 map->odom correction after the latest optimisation.
    """

    keyframes: int = 0
    loops_accepted: int = 0
    loops_rejected: int = 0
    keyframes_as_seen: int = 0
    stage_ms: dict[str, float] = field(default_factory=dict)
    database_bytes_per_keyframe: float = 0.0
    T_map_odom: np.ndarray = field(default_factory=lambda: np.eye(4))


class KeyframeBackend:
    """Descriptor extractor, verifier, descriptor database, pose graph and the keyframes."""

    def __init__(self, config: PipelineConfig, extractor=None, verifier=None):
        """
        Args:
            config: the pipeline configuration (its database, pose graph and descriptor sections).
            extractor: overrides the extractor ``config.descriptor`` names
                (``compute(points (N, 3)) -> PlaceDescriptor``).
            verifier: overrides the verifier ``config.descriptor`` names.
        """
        self.config = config
        self._extractor = extractor or make_extractor(config)
        self._verifier = verifier or make_verifier(config)
        self._lock = threading.RLock()
        self.reset()

    def reset(self) -> None:
        """Forget every keyframe, descriptor, graph node, decision, counter and latency."""
        with self._lock:
            self._database = DescriptorDatabase(self.config.retrieval_database())
            self._graph = PoseGraph(self.config.pose_graph)
            self._keyframes: dict[int, Keyframe] = {}
            self._T_map_odom = np.eye(4)
            self._pending: list[LoopDecision] = []
            self._acceptance = LoopAcceptance(self._verifier, self.config.icp_gates)
            self._accepted = 0
            self._rejected = 0
            self._as_seen = 0
            self._latency = {stage: deque(maxlen=LATENCY_WINDOW) for stage in KEYFRAME_STAGES}

    def restore(self, data: SessionData) -> None:
        """Replace the state with a saved session (its keyframes carry their descriptors)."""
        with self._lock:
            self._graph = PoseGraph.from_state(self.config.pose_graph, data.graph)
            self._database = data.database
            self._keyframes = {kf.id: kf for kf in data.keyframes}

    def place_session(self, session: int, T_map_odom: np.ndarray) -> None:
        """Place a session that no loop has joined to the map yet (``PoseGraph.place_session``): its
        loops to the map are checked against the placement, and map->odom is the placement at once.

        Raises:
            salsa_core.pose_graph.PoseGraphError: the session is already tied to the map frame.
        """
        with self._lock:
            self._graph.place_session(session, T_map_odom)
            self._T_map_odom = self._graph.correction(session)

    # --- the keyframe stages -------------------------------------------------------------

    def process(self, job: KeyframeJob) -> None:
        """Descriptor, retrieval, verification against the candidates, graph update and
        optimisation for one keyframe; its decisions wait for ``drain_decisions``."""
        self.describe(job)
        self.close_loops(job)

    def describe(self, job: KeyframeJob) -> None:
        """The descriptor stage alone: sets ``job.keyframe.descriptor``. It reads no other state, so
        a runner may describe the next keyframe while ``close_loops`` works on this one.

        Raises:
            what the extractor raises for a scan it cannot describe (SALSA: EmptyCloudError).
        """
        t0 = time.perf_counter()
        if job.as_seen_only and isinstance(self._extractor, AsSeenExtractor):
            job.keyframe.descriptor = self._extractor.compute_as_seen(job.scan_points)
            with self._lock:
                self._as_seen += 1
        else:
            job.keyframe.descriptor = self._extractor.compute(job.scan_points)
        self._record("descriptor", t0)

    def close_loops(self, job: KeyframeJob) -> None:
        """Retrieval, verification against the candidates, graph update and optimisation of a
        keyframe that ``describe`` has described, after every keyframe before it.

        The keyframe enters the graph, the keyframe table and the database together, before it is
        verified, so that a saved session always holds each keyframe's descriptor. A verifier that
        raises is logged and the keyframe stays in the map without loops.
        """
        keyframe = job.keyframe
        t0 = time.perf_counter()
        candidates = self._database.query(keyframe.id, keyframe.stamp, keyframe.descriptor, keyframe.session)
        self._record("retrieval", t0)

        stored = keyframe.descriptor.for_storage()  # query-only views are not kept
        with self._lock:
            self._graph.add_keyframe(keyframe.id, keyframe.T_odom_sensor, session=keyframe.session)
            self._keyframes[keyframe.id] = keyframe
            self._database.add(keyframe.id, keyframe.stamp, stored, keyframe.session)
            predicted = [
                self._graph.predicted_relative(keyframe.id, c.match_id, query_session=keyframe.session, match_session=self._keyframes[c.match_id].session)
                for c in candidates
            ]
            T_map_match = [self._graph.T_map_sensor(c.match_id, self._keyframes[c.match_id].session) for c in candidates]

        decisions: list[LoopDecision] = []
        if candidates:
            t0 = time.perf_counter()
            pairs = [(self._keyframes[c.match_id], c) for c in candidates]
            try:
                decisions = self._acceptance.decide(keyframe, pairs, self._keyframes, predicted, T_map_match)
            except Exception:
                logger.exception("keyframe %d: verifying its %d candidates failed; it stays in the map without loops", keyframe.id, len(candidates))
            self._record("verification", t0)
        keyframe.descriptor = stored

        t0 = time.perf_counter()
        loops = [d for d in decisions if d.accepted]
        with self._lock:
            for loop in loops:
                self._graph.add_loop(
                    loop.candidate.query_id, loop.candidate.match_id, loop.T_match_query,
                    query_session=keyframe.session, match_session=self._keyframes[loop.candidate.match_id].session,
                )
            self._graph.optimize()
            self._T_map_odom = self._graph.T_map_odom
            self._accepted += sum(d.accepted for d in decisions)
            self._rejected += sum(not d.accepted for d in decisions)
            self._pending.extend(decisions)
        self._record("optimization", t0)
        for loop in loops:
            logger.info(
                "loop closed: keyframe %d -> %d (%s)",
                keyframe.id, loop.candidate.match_id,
                ", ".join(f"{k}={v:.3g}" for k, v in loop.scores.items()),
            )

    def _estimates(self) -> dict[int, np.ndarray]:
        """T_map_sensor (4, 4) per keyframe id over every session (ids are unique across sessions)."""
        sessions = {kf.session for kf in self._keyframes.values()}
        return {i: T for s in sorted(sessions) for i, T in self._graph.estimates(s).items()}

    def _record(self, stage: str, t0: float) -> None:
        with self._lock:
            self._latency[stage].append((time.perf_counter() - t0) * 1e3)

    # --- queries -------------------------------------------------------------------------

    def drain_decisions(self) -> tuple[LoopDecision, ...]:
        """Loop decisions completed since the last call (each is returned once)."""
        with self._lock:
            decisions, self._pending = tuple(self._pending), []
        return decisions

    def corrected_keyframe_poses(self) -> dict[int, np.ndarray]:
        """T_map_sensor (4, 4) per keyframe id after the latest optimisation."""
        with self._lock:
            return self._estimates()

    def odometry_keyframe_poses(self, session: int) -> dict[int, np.ndarray]:
        """T_odom_sensor (4, 4) per keyframe id of ``session``."""
        with self._lock:
            return {k: kf.T_odom_sensor.copy() for k, kf in self._keyframes.items() if kf.session == session}

    def keyframe_stamps(self) -> dict[int, float]:
        """Stamp (s) per keyframe id, every session."""
        with self._lock:
            return {k: kf.stamp for k, kf in self._keyframes.items()}

    def map_cloud(self, voxel_size_m: float) -> np.ndarray:
        """(M, 3) float32 points of every keyframe (all sessions) in the map frame after the latest
        optimisation, one per voxel of ``voxel_size_m`` (m; see salsa_core.map_cloud). The points are
        merged outside the lock, so the keyframe stages go on meanwhile."""
        with self._lock:
            clouds = {k: kf.points for k, kf in self._keyframes.items()}
            poses = self._estimates()
        return merge_keyframe_clouds(clouds, poses, voxel_size_m)

    def summary(self) -> BackendSummary:
        with self._lock:
            return BackendSummary(
                keyframes=len(self._keyframes),
                loops_accepted=self._accepted,
                loops_rejected=self._rejected,
                keyframes_as_seen=self._as_seen,
                stage_ms={s: float(np.median(v)) for s, v in self._latency.items() if v},
                database_bytes_per_keyframe=self._database.bytes_per_keyframe(),
                T_map_odom=self._T_map_odom.copy(),
            )

    def save(self, path: str | Path) -> Path:
        """Write the session (keyframes, descriptors, pose graph) to ``path`` atomically."""
        with self._lock:
            return write_session(path, SessionData(list(self._keyframes.values()), self._database, self._graph.to_state()))
