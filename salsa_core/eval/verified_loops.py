"""What the pipeline's verifier accepts on a map/query split (``salsa evaluate --verify``).

Retrieval figures say whether a scan of the right place is among a query's candidates. This runs
the pipeline's own verifier (``make_verifier``: SpectralGV, RANSAC, ICP and the gates for SALSA;
ICP and the gates for Scan Context) on the candidates the pipeline's database returns
(``PipelineConfig.retrieval_database``'s ``top_k`` of them), and scores the loops it accepts by their relative pose against the
ground truth. The map is another session, as when the node loads a saved map, and the query scans
are the live session's keyframes, with the ground truth as their odometry. Until a loop joins the
two, there is no odometry prior, so the odometry-agreement gates do not apply, and a loop is
accepted only once the loops of nearby query scans confirm it (salsa_core.verification.session_loops).
The query scans and their accepted loops (the first ``icp_gates.max_accepted`` of each,
salsa_core.verification.loop_acceptance) go into the pipeline's pose graph
(salsa_core.pose_graph) as in the keyframe backend, the map scans as an anchored session: from the
first accepted loop on, the candidates get the graph's predicted relative pose, and a loop that
agrees with it counts it as a confirmation; here the odometry does not drift. Every query scan is verified, also those without a
map scan nearby, since a loop accepted there is as harmful as any other.

A loop is wrong when its ``T_match_query`` is off the ground truth's by more than
``tolerance_m`` or ``tolerance_deg`` (salsa_core.eval.loops.loop_pose_errors). A revisit query
(a map scan within ``revisit_radius_m``) is closed when at least one of its accepted loops is not
wrong.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

from salsa_core.config.database import DatabaseConfig
from salsa_core.config.keyframes import KeyframeConfig
from salsa_core.config.pose_graph import PoseGraphConfig
from salsa_core.config.verification import IcpGatesConfig
from salsa_core.database import DescriptorDatabase
from salsa_core.eval.loops import loop_pose_errors
from salsa_core.eval.progress import progress_interval
from salsa_core.eval.retrieval import MapQuerySplit
from salsa_core.eval.text_table import text_table
from salsa_core.keyframes import KeyframeSelector
from salsa_core.pose_graph import PoseGraph
from salsa_core.types import Keyframe, PlaceDescriptor
from salsa_core.verification.base import Verifier
from salsa_core.verification.loop_acceptance import LoopAcceptance

if TYPE_CHECKING:
    from salsa_core.train.datasets import ScanSequence

logger = logging.getLogger(__name__)

MAP_SESSION = 1
"""Session index of the map keyframes (the queries are session 0)."""

VERIFIED_TABLE_FIELDS = (
    "sequence", "descriptor", "query_scans", "revisits", "closed", "accepted", "wrong", "pose_error_median_m", "pose_error_median_deg",
)
VERIFIED_QUERY_FIELDS = (
    "descriptor", "query_scan", "nearest_map_m", "candidates", "accepted_scan", "accepted_distance_m",
    "pose_error_m", "pose_error_deg", "wrong", "first_rejection",
)


@dataclass(frozen=True)
class VerifiedQuery:
    """The verifier's decisions on one query scan.

    Attributes:
        query_scan: scan index of the query in the sequence.
        nearest_map_m: ground-truth distance to the nearest map scan (m).
        num_candidates: candidates the database returned.
        accepted_scans: (A,) int64 map scans of the accepted loops, in the verifier's order.
        accepted_distance_m: (A,) ground-truth distance query - accepted scan (m).
        pose_error_m, pose_error_deg: (A,) error of each accepted ``T_match_query`` against the
            ground truth's (m, deg).
        wrong: (A,) bool, the error beyond the tolerance (``LoopPoseErrors.is_wrong``).
        first_rejection: the gate that rejected the verifier's first-ranked candidate, '' when it
            was accepted or there was no candidate.
    """

    query_scan: int
    nearest_map_m: float
    num_candidates: int
    accepted_scans: np.ndarray
    accepted_distance_m: np.ndarray
    pose_error_m: np.ndarray
    pose_error_deg: np.ndarray
    wrong: np.ndarray
    first_rejection: str


@dataclass(frozen=True)
class VerifiedLoops:
    """Accepted loops of one descriptor's pipeline verifier over all query scans.

    Attributes:
        descriptor: name shown in the table.
        sequence: sequence name.
        queries: one entry per query scan, in scan order.
        revisit_radius_m: a query is a revisit when a map scan lies within this (m).
        tolerance_m, tolerance_deg: pose error beyond which an accepted loop is wrong (m, deg).
    """

    descriptor: str
    sequence: str
    queries: list[VerifiedQuery]
    revisit_radius_m: float
    tolerance_m: float
    tolerance_deg: float

    @property
    def num_revisits(self) -> int:
        return sum(q.nearest_map_m <= self.revisit_radius_m for q in self.queries)

    @property
    def num_closed(self) -> int:
        """Revisit queries with at least one accepted loop whose pose is right."""
        return sum(q.nearest_map_m <= self.revisit_radius_m and bool(np.any(~q.wrong)) for q in self.queries)

    @property
    def num_accepted(self) -> int:
        return sum(len(q.accepted_scans) for q in self.queries)

    @property
    def num_wrong(self) -> int:
        return sum(int(q.wrong.sum()) for q in self.queries)

    @property
    def closed_fraction(self) -> float:
        """``num_closed / num_revisits``, 0.0 when there is no revisit."""
        return self.num_closed / self.num_revisits if self.num_revisits else 0.0

    def row(self) -> dict[str, float | int | str]:
        """One table row; ``closed`` is a fraction, pose errors are medians over the right loops
        (0.0 when no accepted loop is right)."""
        right_m = [e for q in self.queries for e, w in zip(q.pose_error_m, q.wrong) if not w]
        right_deg = [e for q in self.queries for e, w in zip(q.pose_error_deg, q.wrong) if not w]
        return {
            "sequence": self.sequence,
            "descriptor": self.descriptor,
            "query_scans": len(self.queries),
            "revisits": self.num_revisits,
            "closed": self.closed_fraction,
            "accepted": self.num_accepted,
            "wrong": self.num_wrong,
            "pose_error_median_m": float(np.median(right_m)) if right_m else 0.0,
            "pose_error_median_deg": float(np.median(right_deg)) if right_deg else 0.0,
        }

    def query_rows(self) -> list[dict]:
        """One row per query scan, keyed by VERIFIED_QUERY_FIELDS (the first accepted loop's
        figures; -1 / empty when none was accepted)."""
        rows = []
        for q in self.queries:
            accepted = len(q.accepted_scans) > 0
            rows.append({
                "descriptor": self.descriptor,
                "query_scan": q.query_scan,
                "nearest_map_m": round(q.nearest_map_m, 3),
                "candidates": q.num_candidates,
                "accepted_scan": int(q.accepted_scans[0]) if accepted else -1,
                "accepted_distance_m": round(float(q.accepted_distance_m[0]), 3) if accepted else "",
                "pose_error_m": round(float(q.pose_error_m[0]), 3) if accepted else "",
                "pose_error_deg": round(float(q.pose_error_deg[0]), 3) if accepted else "",
                "wrong": int(q.wrong[0]) if accepted else "",
                "first_rejection": q.first_rejection,
            })
        return rows


def _keyframe(selector: KeyframeSelector, sequence: ScanSequence, scan: int, descriptor: PlaceDescriptor, session: int) -> Keyframe:
    """Scan ``scan`` as the pipeline keeps it: points subsampled by ``keyframes``, the
    ground-truth pose as its odometry pose (the map guard and the ambiguity check read it)."""
    keyframe = selector.make_keyframe(scan, float(sequence.stamps[scan]), sequence.poses[scan], sequence.load(scan), session)
    keyframe.descriptor = descriptor
    return keyframe


def verify_map_queries(
    descriptors: Sequence[PlaceDescriptor],
    sequence: ScanSequence,
    split: MapQuerySplit,
    verifier: Verifier,
    descriptor: str,
    *,
    database: DatabaseConfig | None = None,
    keyframes: KeyframeConfig | None = None,
    gates: IcpGatesConfig | None = None,
    pose_graph: PoseGraphConfig | None = None,
    revisit_radius_m: float = 5.0,
    tolerance_m: float = 2.0,
    tolerance_deg: float = 5.0,
) -> VerifiedLoops:
    """Verify every query scan against the map scans as the pipeline would.

    Args:
        descriptors: per scan of ``sequence``, the descriptor the verifier expects (SALSA ones
            with their local features for the SALSA verifier).
        sequence: the scans (sensor frame, m) and their ground-truth ``T_world_sensor``.
        split: which scans form the map and which are queries.
        verifier: the pipeline's verifier (``salsa_core.factories.make_verifier``).
        descriptor: name shown in the table.
        database: retrieval settings (``top_k`` candidates per query); None = defaults.
        keyframes: point subsampling of the keyframes; None = defaults.
        gates: the ``cross_session_*`` confirmation of loops to the map and ``max_accepted``; None = defaults.
        pose_graph: the graph whose estimate gives the candidates their prior; None = defaults.
        revisit_radius_m, tolerance_m, tolerance_deg: see :class:`VerifiedLoops`.

    Raises:
        ValueError: ``descriptors`` and ``sequence`` differ in length, or the split is empty.
    """
    if len(descriptors) != len(sequence):
        raise ValueError(f"{len(descriptors)} descriptors for {len(sequence)} scans; give one per scan")
    if not len(split.map_indices) or not len(split.query_indices):
        raise ValueError(
            f"the split has {len(split.map_indices)} map and {len(split.query_indices)} query scans; "
            "verification needs both (change --map-duration)"
        )
    database_config = (database or DatabaseConfig()).model_copy(update={"exclude_recent_s": 0.0})
    selector = KeyframeSelector(keyframes or KeyframeConfig())
    positions = sequence.poses[:, :3, 3]
    store = DescriptorDatabase(database_config)
    map_keyframes: dict[int, Keyframe] = {}
    graph = PoseGraph(pose_graph or PoseGraphConfig())
    for scan in tqdm(split.map_indices, desc=f"{descriptor} map keyframes", unit="scan", leave=False, mininterval=progress_interval()):
        map_keyframes[int(scan)] = _keyframe(selector, sequence, int(scan), descriptors[scan], MAP_SESSION)
        graph.add_keyframe(int(scan), map_keyframes[int(scan)].T_odom_sensor, session=MAP_SESSION)
        store.add(int(scan), float(sequence.stamps[scan]), descriptors[scan], session=MAP_SESSION)
    nearest_m, _ = cKDTree(positions[split.map_indices]).query(positions[split.query_indices], k=1)
    ground_truth = {i: sequence.poses[i] for i in range(len(sequence))}
    gates = gates or IcpGatesConfig()
    acceptance = LoopAcceptance(verifier, gates)
    queries = []
    for scan, nearest in tqdm(zip(split.query_indices, nearest_m), total=len(nearest_m), desc=f"{descriptor} verify", unit="query", leave=False, mininterval=progress_interval()):
        query = _keyframe(selector, sequence, int(scan), descriptors[scan], 0)
        candidates = store.query(query.id, query.stamp, query.descriptor, session=0)
        graph.add_keyframe(query.id, query.T_odom_sensor, session=0)
        pairs = [(map_keyframes[c.match_id], c) for c in candidates]
        priors = [graph.predicted_relative(query.id, c.match_id, match_session=MAP_SESSION) for c in candidates]
        placed = [graph.T_map_sensor(c.match_id, MAP_SESSION) for c in candidates]
        decisions = acceptance.decide(query, pairs, map_keyframes, priors, placed)
        accepted = [d for d in decisions if d.accepted]
        for loop in accepted:  # as in the keyframe backend
            graph.add_loop(query.id, loop.candidate.match_id, loop.T_match_query, query_session=0, match_session=MAP_SESSION)
        graph.optimize()
        errors = loop_pose_errors([(d.candidate, d.T_match_query) for d in accepted], ground_truth, tolerance_m=tolerance_m, tolerance_deg=tolerance_deg)
        scans = np.array([d.candidate.match_id for d in accepted], dtype=np.int64)
        first = decisions[0] if decisions else None
        queries.append(VerifiedQuery(
            query_scan=int(scan),
            nearest_map_m=float(nearest),
            num_candidates=len(candidates),
            accepted_scans=scans,
            accepted_distance_m=np.linalg.norm(positions[scans] - positions[scan], axis=1),
            pose_error_m=errors.translation_m,
            pose_error_deg=errors.rotation_deg,
            wrong=errors.is_wrong,
            first_rejection=first.failure.gate if first is not None and first.failure is not None else "",
        ))
    result = VerifiedLoops(descriptor, sequence.name, queries, float(revisit_radius_m), float(tolerance_m), float(tolerance_deg))
    logger.info(
        "%s: %d of %d revisits closed, %d loops accepted, %d wrong",
        descriptor, result.num_closed, result.num_revisits, result.num_accepted, result.num_wrong,
    )
    return result


def format_verified_table(results: Sequence[VerifiedLoops]) -> str:
    """A plain-text table, one row per descriptor, ``closed`` in percent."""
    return text_table([result.row() for result in results], VERIFIED_TABLE_FIELDS, percent={"closed"})
