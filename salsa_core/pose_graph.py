"""Keyframe pose graph over GTSAM iSAM2: odometry chains, robust loop factors, map->odom.

Variables are ``T_map_sensor`` of every keyframe (one gtsam.Pose3 each). Factors:
- a prior on the very first keyframe of the graph at its odometry pose (sigma ``prior_sigma``):
  it fixes the map frame, so the map frame starts equal to that session's odom frame;
- a BetweenFactor from each keyframe to the previous keyframe of the same session, measuring
  their odometry motion ``inv(T_odom_prev) @ T_odom_cur`` (Gaussian);
- a BetweenFactor per loop closure ``match -> query`` measuring ``T_match_query`` with the
  configured robust kernel (Cauchy by default), removable by its handle.

Sessions (maps recorded at other times): keyframes are identified by ``(session, id)``. The first
keyframe of every session after the first gets only a weak prior (``session_prior_sigma_*``) at
its odometry pose, so it "floats" until a loop ties it to an anchored session. The FIRST loop
that joins a floating session to an anchored one re-initialises the floating session: all its
estimates (and its weak prior) are moved rigidly so that this loop holds exactly, and iSAM2 is
rebuilt. A robust kernel alone could not do this: the initial residual of such a loop is huge,
so the kernel would down-weight it to nothing. A wrong first joining loop therefore misplaces the
session; the keyframe backend therefore accepts an inter-session loop only once nearby keyframes'
loops confirm it (salsa_core.verification.session_loops). Loops between two floating sessions are added
without re-initialisation. An outside placement of a floating session (``place_session``: an
operator's initial pose) moves it the same way but leaves it floating: it only lets the verifier
check its loops against a prediction until the first loop joins it.

REP-105: only ``T_map_odom`` (per session) changes when a loop closes; odometry poses never do.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TypedDict

import gtsam
import numpy as np

from salsa_core.config.pose_graph import PoseGraphConfig
from salsa_core.geometry import as_transform, invert_transform
from salsa_core.io.array_file import ArrayFileError, ArrayFileFormat, read_array_file, write_array_file

logger = logging.getLogger(__name__)

_SESSION_KEY_SHIFT = 32  # gtsam key = session << 32 | keyframe id


class PoseGraphError(ValueError):
    """A pose-graph call refers to unknown keyframes or loops, or passes invalid values."""


class PoseGraphFileError(ArrayFileError):
    """A pose-graph file is missing, of another kind, truncated or corrupt."""


FILE_FORMAT = ArrayFileFormat(b"SALSAPG\0", 1, "pose graph", PoseGraphFileError)


def _rigid(T: np.ndarray, name: str) -> np.ndarray:
    """``T`` as a validated (4, 4) float64 rigid transform (geometry.as_transform); PoseGraphError if it is not one."""
    try:
        return as_transform(T, name)
    except ValueError as error:
        raise PoseGraphError(str(error)) from None


@dataclass(frozen=True)
class NodeKey:
    """A keyframe of the graph: its session and its id within that session."""

    session: int
    id: int

    @property
    def gtsam_key(self) -> int:
        return (self.session << _SESSION_KEY_SHIFT) | self.id


@dataclass(frozen=True)
class LoopRecord:
    """One loop factor of the graph.

    Attributes:
        handle: the id ``add_loop`` returned; pass it to ``remove_loop``.
        query: the query keyframe.
        match: the matched (older) keyframe.
        T_match_query: (4, 4) float64 measured pose of the query sensor in the match sensor frame.
        information: (6, 6) float64 information matrix in GTSAM tangent order (rotation rad,
            then translation m).
    """

    handle: int
    query: NodeKey
    match: NodeKey
    T_match_query: np.ndarray
    information: np.ndarray


class PoseGraphState(TypedDict):
    """Everything needed to rebuild a PoseGraph; every value is a numeric numpy array.

    K keyframes in insertion order, S sessions in order of first appearance, L loops.
    """

    keyframe_sessions: np.ndarray  # (K,) int64
    keyframe_ids: np.ndarray  # (K,) int64
    T_odom_sensor: np.ndarray  # (K, 4, 4) float64 odometry poses
    T_map_sensor: np.ndarray  # (K, 4, 4) float64 current estimates
    linearization_point: np.ndarray  # (K, 4, 4) float64 iSAM2 linearisation point (initial values on rebuild)
    session_ids: np.ndarray  # (S,) int64
    session_priors: np.ndarray  # (S, 4, 4) float64 prior mean of each session's first keyframe
    session_anchored: np.ndarray  # (S,) bool, tied to the map frame by the first prior or a loop
    loop_handles: np.ndarray  # (L,) int64
    loop_query_sessions: np.ndarray  # (L,) int64
    loop_query_ids: np.ndarray  # (L,) int64
    loop_match_sessions: np.ndarray  # (L,) int64
    loop_match_ids: np.ndarray  # (L,) int64
    T_match_query: np.ndarray  # (L, 4, 4) float64
    loop_information: np.ndarray  # (L, 6, 6) float64
    next_loop_handle: np.ndarray  # (1,) int64, the handle the next add_loop returns


class PoseGraph:
    """Incremental keyframe pose graph (iSAM2).

    Args:
        config: pose-graph section (sigmas, robust kernel, iSAM2 settings).
    """

    def __init__(self, config: PoseGraphConfig) -> None:
        self.config = config
        self._odom_noise = gtsam.noiseModel.Diagonal.Sigmas(np.array(config.odom_sigmas))
        self._default_loop_information = np.diag(
            1.0 / np.array([config.loop_sigma_rot_rad] * 3 + [config.loop_sigma_trans_m] * 3) ** 2
        )
        self._odometry: dict[NodeKey, np.ndarray] = {}  # insertion order
        self._last_in_session: dict[int, NodeKey] = {}
        self._session_prior: dict[int, np.ndarray] = {}  # first-appearance order
        self._anchored: dict[int, bool] = {}
        self._placed: dict[int, np.ndarray] = {}  # T_map_odom given by place_session, until a loop joins the session
        self._loops: dict[int, LoopRecord] = {}
        self._loop_factor_index: dict[int, int] = {}
        self._next_handle = 0
        self._latest: NodeKey | None = None
        self._isam = self._new_isam()

    # ------------------------------------------------------------------ building the graph

    def add_keyframe(self, keyframe_id: int, T_odom_sensor: np.ndarray, session: int = 0) -> None:
        """Add a keyframe with its odometry pose.

        The first keyframe of the graph gets a tight prior at its odometry pose; the first of a
        later session a weak one; every other keyframe an odometry factor from the previous
        keyframe of its session. Its initial estimate is the session's current ``T_map_odom``
        composed with ``T_odom_sensor``.

        Args:
            keyframe_id: >= 0, strictly increasing within a session.
            T_odom_sensor: (4, 4) float64 odometry pose of the keyframe.
            session: mapping session (>= 0).

        Raises:
            PoseGraphError: a duplicate or non-increasing id, a bad session, an invalid pose.
        """
        key = self._next_key(session, keyframe_id, "")
        T_odom = _rigid(T_odom_sensor, f"T_odom_sensor of keyframe {keyframe_id}")
        previous = self._last_in_session.get(session)
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        if previous is None:
            self._session_prior[session] = self._placed.get(session, np.eye(4)) @ T_odom
            self._anchored[session] = not self._odometry
            graph.add(self._prior_factor(session, key))
            initial = self._session_prior[session]
        else:
            graph.add(self._odometry_factor(previous, self._odometry[previous], key, T_odom))
            initial = self.correction(session) @ T_odom
        values.insert(key.gtsam_key, gtsam.Pose3(initial))
        self._isam.update(graph, values)
        self._odometry[key] = T_odom
        self._last_in_session[session] = key
        self._latest = key

    def add_loop(
        self,
        query_id: int,
        match_id: int,
        T_match_query: np.ndarray,
        *,
        sigmas: np.ndarray | None = None,
        information: np.ndarray | None = None,
        query_session: int = 0,
        match_session: int = 0,
    ) -> int:
        """Add a robust loop factor between two keyframes already in the graph.

        Args:
            query_id: id of the query (newer) keyframe.
            match_id: id of the matched keyframe.
            T_match_query: (4, 4) float64 pose of the query sensor in the match sensor frame.
            sigmas: (6,) standard deviations, rotation first (rad x3, then m x3); or
            information: (6, 6) information matrix in the same order. Neither: the config's
                loop sigmas.
            query_session, match_session: sessions of the two keyframes.

        Returns:
            The loop handle, for ``remove_loop``.

        Raises:
            PoseGraphError: unknown keyframes, a self-loop, an invalid pose or noise.
        """
        query, match = NodeKey(query_session, query_id), NodeKey(match_session, match_id)
        self._check_loop_keyframes(query, match)
        T = _rigid(T_match_query, "T_match_query")
        record = LoopRecord(self._next_handle, query, match, T, self._loop_information(sigmas, information))
        self._next_handle += 1
        floating = self._floating_session_joined_by(record)
        if floating is not None:
            self._loops[record.handle] = record
            self._align_session(floating, record)
        else:
            graph = gtsam.NonlinearFactorGraph()
            graph.add(self._loop_factor(record))
            result = self._isam.update(graph, gtsam.Values())
            self._loops[record.handle] = record
            self._loop_factor_index[record.handle] = int(result.getNewFactorsIndices()[0])
        return record.handle

    def place_session(self, session: int, T_map_odom: np.ndarray) -> None:
        """Place a session that no loop has tied to the map frame yet where an outside source says
        its odometry frame lies (an operator's initial pose).

        Its keyframes, and those it adds later, are moved there rigidly, weak prior included: no
        factor is added and the session stays floating, so the first loop that joins it still moves
        it so that the loop holds. Until then ``predicted_relative`` predicts its loops to other
        placed or anchored sessions from the placement, and the verifier's odometry gates refuse
        look-alikes far from it. A later call replaces an earlier one. Placements are not saved.

        Args:
            session: the floating session (it may have no keyframe yet).
            T_map_odom: (4, 4) float64 pose of the session's odometry frame in the map frame.

        Raises:
            PoseGraphError: the session is already tied to the map frame, or the pose is not rigid.
        """
        T = _rigid(T_map_odom, "T_map_odom")
        if self.is_anchored(session):
            raise PoseGraphError(f"session {session} is already tied to the map frame (by the graph's first prior or a loop); "
                                 "a placement applies only before that")
        self._placed[session] = T
        if session not in self._session_prior:
            return
        initial = self._current_estimates()
        logger.info("session %d placed in the map frame from outside the graph; graph rebuilt", session)
        self._move_session(session, T @ invert_transform(self.correction(session)), initial)

    def is_placed(self, session: int) -> bool:
        """Whether ``session`` lies in the map frame: anchored, or placed by ``place_session``."""
        return self.is_anchored(session) or session in self._placed

    def remove_loop(self, handle: int) -> None:
        """Remove a loop factor added by ``add_loop``; call ``optimize()`` to re-converge.

        Raises:
            PoseGraphError: unknown (or already removed) handle.
        """
        if handle not in self._loops:
            raise PoseGraphError(f"no loop with handle {handle}; it was never added or is already removed")
        factor_index = self._loop_factor_index.pop(handle)
        del self._loops[handle]
        self._isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [factor_index])

    def optimize(self) -> None:
        """Run ``config.extra_iterations`` more iSAM2 updates (relinearise and re-solve)."""
        for _ in range(self.config.extra_iterations):
            self._isam.update()

    # ------------------------------------------------------------------ reading results

    @property
    def num_keyframes(self) -> int:
        return len(self._odometry)

    @property
    def loops(self) -> tuple[LoopRecord, ...]:
        """The loop factors currently in the graph, in the order they were added."""
        return tuple(self._loops.values())

    def is_anchored(self, session: int) -> bool:
        """Whether ``session`` is tied to the map frame (by the graph's first prior or a loop
        to an anchored session); False for a session without keyframes."""
        return bool(self._anchored.get(session, False))

    def estimates(self, session: int = 0) -> dict[int, np.ndarray]:
        """Optimised ``T_map_sensor`` (4, 4) float64 of every keyframe of ``session``, by id."""
        values = self._isam.calculateEstimate()
        return {key.id: values.atPose3(key.gtsam_key).matrix() for key in self._odometry if key.session == session}

    def T_map_sensor(self, keyframe_id: int, session: int = 0) -> np.ndarray:
        """Optimised (4, 4) float64 pose of one keyframe in the map frame."""
        key = NodeKey(session, keyframe_id)
        if key not in self._odometry:
            raise PoseGraphError(f"keyframe {keyframe_id} of session {session} is not in the graph")
        return self._isam.calculateEstimatePose3(key.gtsam_key).matrix()

    def predicted_relative(self, query_id: int, match_id: int, *, query_session: int = 0, match_session: int = 0) -> np.ndarray | None:
        """(4, 4) float64 ``T_match_query`` implied by the current estimate: the odometry-implied
        pose a loop between the two keyframes is checked against. None when either keyframe is not
        in the graph, and across sessions until a loop or ``place_session`` has put both in the map
        frame (no odometry links them before)."""
        query, match = NodeKey(query_session, query_id), NodeKey(match_session, match_id)
        if query not in self._odometry or match not in self._odometry:
            return None
        if query_session != match_session and not (self.is_placed(query_session) and self.is_placed(match_session)):
            return None
        return invert_transform(self.T_map_sensor(match_id, match_session)) @ self.T_map_sensor(query_id, query_session)

    def correction(self, session: int) -> np.ndarray:
        """(4, 4) float64 ``T_map_odom`` of ``session``: its latest keyframe's optimised pose
        composed with the inverse of that keyframe's odometry pose; before its first keyframe, its
        ``place_session`` placement."""
        latest = self._last_in_session.get(session)
        if latest is None and session in self._placed:
            return self._placed[session].copy()
        if latest is None:
            raise PoseGraphError(f"session {session} has no keyframes")
        return self.T_map_sensor(latest.id, session) @ invert_transform(self._odometry[latest])

    @property
    def T_map_odom(self) -> np.ndarray:
        """(4, 4) float64 map->odom of the session of the latest keyframe; identity when empty."""
        return np.eye(4) if self._latest is None else self.correction(self._latest.session)

    def loop_residual(self, handle: int) -> float:
        """Whitened (Mahalanobis, sigma units) residual norm of a loop at the current estimate.

        Loops the robust kernel rejected keep large residuals (>> robust_kernel_param).
        """
        if handle not in self._loops:
            raise PoseGraphError(f"no loop with handle {handle}")
        record = self._loops[handle]
        measured = gtsam.Pose3(record.T_match_query)
        predicted = gtsam.Pose3(invert_transform(self.T_map_sensor(record.match.id, record.match.session))
                                @ self.T_map_sensor(record.query.id, record.query.session))
        error = gtsam.Pose3.Logmap(measured.between(predicted))
        return float(np.sqrt(error @ record.information @ error))

    # ------------------------------------------------------------------ persistence

    def to_state(self) -> PoseGraphState:
        """The graph as a plain dict of numpy arrays (see PoseGraphState)."""
        keys = list(self._odometry)
        values = self._isam.calculateEstimate()
        theta = self._isam.getLinearizationPoint()
        loops = list(self._loops.values())
        sessions = list(self._session_prior)
        return PoseGraphState(
            keyframe_sessions=np.array([k.session for k in keys], dtype=np.int64),
            keyframe_ids=np.array([k.id for k in keys], dtype=np.int64),
            T_odom_sensor=np.array([self._odometry[k] for k in keys], dtype=np.float64).reshape(-1, 4, 4),
            T_map_sensor=np.array([values.atPose3(k.gtsam_key).matrix() for k in keys], dtype=np.float64).reshape(-1, 4, 4),
            linearization_point=np.array([theta.atPose3(k.gtsam_key).matrix() for k in keys], dtype=np.float64).reshape(-1, 4, 4),
            session_ids=np.array(sessions, dtype=np.int64),
            session_priors=np.array([self._session_prior[s] for s in sessions], dtype=np.float64).reshape(-1, 4, 4),
            session_anchored=np.array([self._anchored[s] for s in sessions], dtype=bool),
            loop_handles=np.array([r.handle for r in loops], dtype=np.int64),
            loop_query_sessions=np.array([r.query.session for r in loops], dtype=np.int64),
            loop_query_ids=np.array([r.query.id for r in loops], dtype=np.int64),
            loop_match_sessions=np.array([r.match.session for r in loops], dtype=np.int64),
            loop_match_ids=np.array([r.match.id for r in loops], dtype=np.int64),
            T_match_query=np.array([r.T_match_query for r in loops], dtype=np.float64).reshape(-1, 4, 4),
            loop_information=np.array([r.information for r in loops], dtype=np.float64).reshape(-1, 6, 6),
            next_loop_handle=np.array([self._next_handle], dtype=np.int64),
        )

    @classmethod
    def from_state(cls, config: PoseGraphConfig, state: PoseGraphState, session_offset: int = 0) -> PoseGraph:
        """Rebuild a graph from ``to_state()`` output.

        iSAM2 restarts from the saved linearisation point and solves the whole graph there, so the
        rebuilt estimates equal the saved graph's (to rounding) when that one had converged. Saved
        right after a loop, before iSAM2's updates (``config.extra_iterations`` per keyframe) had
        converged, the rebuilt estimates are the converged ones and can differ by centimetres.

        Args:
            config: pose-graph section of the new graph.
            state: the saved state.
            session_offset: added to every session index, e.g. to load a saved map as session 1
                and run the live session as 0 (it then starts floating, see the module doc).

        Raises:
            PoseGraphError: missing keys, inconsistent array shapes, keyframe ids that do not
                increase within a session, a session without its prior, invalid poses, loops between unknown or identical
                keyframes, loop information that is not finite symmetric positive definite, or
                loop handles that repeat or are not below ``next_loop_handle``.
        """
        missing = set(PoseGraphState.__annotations__) - set(state)
        if missing:
            raise PoseGraphError(f"pose-graph state lacks {sorted(missing)}; was it written by PoseGraph.save?")
        counts = {
            "keyframe": {len(state[name]) for name in ("keyframe_sessions", "keyframe_ids", "T_odom_sensor", "T_map_sensor",
                                                       "linearization_point")},
            "session": {len(state[name]) for name in ("session_ids", "session_priors", "session_anchored")},
            "loop": {len(state[name]) for name in ("loop_handles", "loop_query_sessions", "loop_query_ids",
                                                   "loop_match_sessions", "loop_match_ids", "T_match_query", "loop_information")},
        }
        for what, sizes in counts.items():
            if len(sizes) != 1:
                raise PoseGraphError(f"pose-graph state has {what} arrays of different lengths {sorted(sizes)}; the file is corrupt")
        graph = cls(config)
        initial: dict[NodeKey, np.ndarray] = {}
        for session, keyframe_id, T_odom, theta in zip(state["keyframe_sessions"], state["keyframe_ids"],
                                                       state["T_odom_sensor"], state["linearization_point"]):
            key = graph._next_key(int(session) + session_offset, int(keyframe_id), "pose-graph state (check session_offset or the file): ")
            graph._odometry[key] = _rigid(T_odom, "T_odom_sensor")
            graph._last_in_session[key.session] = key
            graph._latest = key
            initial[key] = _rigid(theta, "linearization_point")
        for session, prior, anchored in zip(state["session_ids"], state["session_priors"], state["session_anchored"]):
            graph._session_prior[int(session) + session_offset] = _rigid(prior, "session prior")
            graph._anchored[int(session) + session_offset] = bool(anchored)
        without_prior = sorted({key.session for key in graph._odometry} - set(graph._session_prior))
        if without_prior:
            raise PoseGraphError(f"pose-graph state has keyframes of sessions {without_prior} but no session prior for them; the file is corrupt")
        next_handle = int(np.asarray(state["next_loop_handle"]).reshape(-1)[0])
        for i, handle in enumerate(state["loop_handles"]):
            query = NodeKey(int(state["loop_query_sessions"][i]) + session_offset, int(state["loop_query_ids"][i]))
            match = NodeKey(int(state["loop_match_sessions"][i]) + session_offset, int(state["loop_match_ids"][i]))
            graph._check_loop_keyframes(query, match)
            if int(handle) in graph._loops or not 0 <= int(handle) < next_handle:
                raise PoseGraphError(f"pose-graph state: loop handle {int(handle)} repeats or is not below next_loop_handle "
                                     f"({next_handle}); the file is corrupt")
            record = LoopRecord(int(handle), query, match, _rigid(state["T_match_query"][i], "T_match_query"),
                                graph._loop_information(None, state["loop_information"][i]))
            graph._loops[record.handle] = record
        graph._next_handle = next_handle
        graph._rebuild(initial)
        return graph

    def save(self, path: str | Path) -> Path:
        """Write ``to_state()`` to ``path`` (salsa_core.io.array_file, atomic); returns the path."""
        return write_array_file(path, FILE_FORMAT, {"format": "salsa_ros.pose_graph"}, dict(self.to_state()))

    @classmethod
    def load(cls, path: str | Path, config: PoseGraphConfig, session_offset: int = 0) -> PoseGraph:
        """Rebuild a graph saved by ``save`` (see ``from_state``).

        Raises:
            PoseGraphFileError: the file is missing, of another kind, truncated or corrupt.
        """
        _, arrays = read_array_file(path, FILE_FORMAT)
        return cls.from_state(config, arrays, session_offset)  # type: ignore[arg-type]

    # ------------------------------------------------------------------ internals

    def _new_isam(self) -> gtsam.ISAM2:
        # QR, not Cholesky: with a weak session prior beside tight odometry factors, Cholesky
        # reports an indeterminate system (measured: it fails at 1000 m vs 0.05 m sigmas, QR
        # solves it); QR costs ~1.5x per loop step (bench/bench_pose_graph.py).
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.config.relinearize_threshold)
        params.relinearizeSkip = self.config.relinearize_skip
        params.setFactorization("QR")
        return gtsam.ISAM2(params)

    def _prior_factor(self, session: int, key: NodeKey) -> gtsam.PriorFactorPose3:
        anchor = session == next(iter(self._session_prior))
        if anchor:
            sigmas = np.full(6, self.config.prior_sigma)
        else:
            sigmas = np.array([self.config.session_prior_sigma_rot_rad] * 3 + [self.config.session_prior_sigma_trans_m] * 3)
        return gtsam.PriorFactorPose3(key.gtsam_key, gtsam.Pose3(self._session_prior[session]),
                                      gtsam.noiseModel.Diagonal.Sigmas(sigmas))

    def _odometry_factor(self, previous: NodeKey, T_odom_previous: np.ndarray, key: NodeKey, T_odom: np.ndarray):
        motion = invert_transform(T_odom_previous) @ T_odom
        return gtsam.BetweenFactorPose3(previous.gtsam_key, key.gtsam_key, gtsam.Pose3(motion), self._odom_noise)

    def _loop_factor(self, record: LoopRecord) -> gtsam.BetweenFactorPose3:
        noise = gtsam.noiseModel.Gaussian.Information(record.information)
        if self.config.robust_kernel == "cauchy":
            noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(self.config.robust_kernel_param), noise)
        elif self.config.robust_kernel == "huber":
            noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(self.config.robust_kernel_param), noise)
        return gtsam.BetweenFactorPose3(record.match.gtsam_key, record.query.gtsam_key, gtsam.Pose3(record.T_match_query), noise)

    def _next_key(self, session: int, keyframe_id: int, where: str) -> NodeKey:
        """The key of a keyframe that joins ``session`` after the session's others.

        Raises:
            PoseGraphError (its message starts with ``where``): a session < 0, an id outside
                [0, 2^32), or an id not above the session's last.
        """
        if session < 0 or not 0 <= keyframe_id < 1 << _SESSION_KEY_SHIFT:
            raise PoseGraphError(f"{where}session ({session}) and keyframe_id ({keyframe_id}) must be >= 0 and id < 2^32")
        previous = self._last_in_session.get(session)
        if previous is not None and keyframe_id <= previous.id:
            raise PoseGraphError(f"{where}keyframe ids must increase within session {session}: got {keyframe_id} after {previous.id}")
        return NodeKey(session, keyframe_id)

    def _check_loop_keyframes(self, query: NodeKey, match: NodeKey) -> None:
        """Raise PoseGraphError unless both keyframes are in the graph and differ."""
        for role, key in (("query", query), ("match", match)):
            if key not in self._odometry:
                raise PoseGraphError(f"{role} keyframe {key.id} of session {key.session} is not in the graph; add_keyframe it first")
        if query == match:
            raise PoseGraphError(f"a loop needs two different keyframes, got {query} twice")

    def _loop_information(self, sigmas: np.ndarray | None, information: np.ndarray | None) -> np.ndarray:
        if sigmas is not None and information is not None:
            raise PoseGraphError("pass sigmas or information for a loop, not both")
        if sigmas is not None:
            sigmas = np.asarray(sigmas, dtype=np.float64).reshape(-1)
            if sigmas.shape != (6,) or not np.all(np.isfinite(sigmas)) or np.any(sigmas <= 0):
                raise PoseGraphError(f"loop sigmas must be 6 positive numbers (rad x3, m x3), got {sigmas.tolist()}")
            return np.diag(1.0 / sigmas**2)
        if information is not None:
            information = np.array(information, dtype=np.float64)
            if information.shape != (6, 6) or not np.all(np.isfinite(information)):
                raise PoseGraphError(f"loop information must be a finite (6, 6) matrix, got shape {information.shape}")
            if not np.allclose(information, information.T) or np.linalg.eigvalsh(information).min() <= 0:
                raise PoseGraphError("loop information must be symmetric positive definite (rotation rows first)")
            return information
        return self._default_loop_information.copy()

    def _floating_session_joined_by(self, record: LoopRecord) -> int | None:
        query_anchored = self._anchored[record.query.session]
        match_anchored = self._anchored[record.match.session]
        if query_anchored == match_anchored:
            return None
        return record.match.session if query_anchored else record.query.session

    def _align_session(self, session: int, record: LoopRecord) -> None:
        """Move a floating session rigidly so that ``record`` holds exactly, then rebuild iSAM2."""
        initial = self._current_estimates()
        if record.query.session == session:
            moved, target = record.query, initial[record.match] @ record.T_match_query
        else:
            moved, target = record.match, initial[record.query] @ invert_transform(record.T_match_query)
        self._anchored[session] = True
        self._placed.pop(session, None)
        logger.info("session %d joined the map by loop %d (query %s, match %s); graph rebuilt",
                    session, record.handle, record.query, record.match)
        self._move_session(session, target @ invert_transform(initial[moved]), initial)

    def _current_estimates(self) -> dict[NodeKey, np.ndarray]:
        """(4, 4) T_map_sensor per keyframe at the current estimate."""
        values = self._isam.calculateEstimate()
        return {key: values.atPose3(key.gtsam_key).matrix() for key in self._odometry}

    def _move_session(self, session: int, shift: np.ndarray, initial: dict[NodeKey, np.ndarray]) -> None:
        """Move ``session``'s estimates in ``initial`` and its weak prior by ``shift`` (4, 4,
        T_map_new_map_old), then rebuild iSAM2 from ``initial``."""
        for key in initial:
            if key.session == session:
                initial[key] = shift @ initial[key]
        self._session_prior[session] = shift @ self._session_prior[session]
        self._rebuild(initial)

    def _rebuild(self, initial: dict[NodeKey, np.ndarray]) -> None:
        """Recreate iSAM2 from the stored keyframes and loops, starting at ``initial`` poses."""
        self._isam = self._new_isam()
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        previous_in_session: dict[int, NodeKey] = {}
        for key, T_odom in self._odometry.items():
            previous = previous_in_session.get(key.session)
            if previous is None:
                graph.add(self._prior_factor(key.session, key))
            else:
                graph.add(self._odometry_factor(previous, self._odometry[previous], key, T_odom))
            previous_in_session[key.session] = key
            values.insert(key.gtsam_key, gtsam.Pose3(initial[key]))
        self._loop_factor_index = {}
        for record in self._loops.values():
            self._loop_factor_index[record.handle] = int(graph.size())
            graph.add(self._loop_factor(record))
        self._isam.update(graph, values)
        self.optimize()
