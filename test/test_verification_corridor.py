"""No false loop in the simulated corridor of identical bays (salsa_core.sim), for both verifiers.

The database holds keyframes of a first pass along the corridor, the queries come from the way
back and a third pass. Candidates are the top 5 of a Scan Context retrieval, as in the pipeline,
so bay-aliased places (6 m apart, geometrically identical) are among them, plus the true nearest
keyframe when retrieval missed it. SALSA keyframes carry hand-crafted FPFH local features (no
trained SALSA weights). Odometry drifts by 1% of the path and 0.2 deg per 10 m.

A false loop is an accepted decision whose T_match_query is more than 1 m or 5 deg from the truth.
With the odometry-implied poses (same session, as the pipeline passes them) no false loop passes
either verifier; without them (another session) only the ambiguity gate remains, and neither
lets a bay-aliased loop through (the SALSA verifier did, with its earlier SpectralGV ranking).
"""

from dataclasses import dataclass

import numpy as np
import pytest

from salsa_core.config.scan_context import ScanContextConfig
from salsa_core.config.verification import IcpGatesConfig
from salsa_core.descriptor.salsa_descriptor import SalsaDescriptor
from salsa_core.descriptor.scan_context import ScanContextDescriptor, ScanContextExtractor
from salsa_core.geometry import invert_transform, make_transform, rotation_angle, voxel_downsample, yaw_matrix
from salsa_core.sim.config import simulation_preset
from salsa_core.sim.corridor import build_corridor
from salsa_core.sim.scanner import render_scan
from salsa_core.sim.sensors import make_sensor
from salsa_core.sim.trajectory import Trajectory
from salsa_core.types import Keyframe, LoopCandidate
from salsa_core.verification.fpfh import fpfh_features
from salsa_core.verification.icp_verifier import IcpVerifier
from salsa_core.verification.salsa_verifier import SalsaVerifier

FALSE_LOOP_M = 1.0
FALSE_LOOP_DEG = 5.0
TOP_K = 5
LANE_Y_M = 0.4
DRIFT_PER_M = 0.01  # odometry translation drift per metre of path
KEYPOINT_MIN_Z_M = -0.4  # sensor frame: drop the floor (sensor 0.6 m above it)


@dataclass
class Scan:
    keyframe: Keyframe
    T_world_sensor: np.ndarray
    scan_context: ScanContextDescriptor


class Corridor:
    def __init__(self):
        self.config = simulation_preset("corridor")
        self.scene = build_corridor(self.config.corridor).scene
        self.sensor = make_sensor(self.config.sensor)
        self.scan_context = ScanContextExtractor(ScanContextConfig(sensor_height_m=0.6, max_range_m=30.0))

    def scan(self, id_: int, x_m: float, pass_index: int) -> Scan:
        outbound = pass_index % 2 == 0
        T_world = make_transform(yaw_matrix(0.0 if outbound else np.pi), [x_m, -LANE_Y_M if outbound else LANE_Y_M, 0.6])
        trajectory = Trajectory(np.array([0.0, 1.0]), np.stack([T_world, T_world]))
        cloud = render_scan(self.scene, self.sensor, trajectory, 0.0, self.config.noise, np.random.default_rng(id_), 0.0, "lidar")
        points = voxel_downsample(cloud.points, 0.5)
        keypoints = points[points[:, 2] > KEYPOINT_MIN_Z_M]
        path_m = 52.0 * pass_index + (x_m - 4.0 if outbound else 56.0 - x_m)
        T_odom = make_transform(yaw_matrix(0.002 * path_m / 10.0), [DRIFT_PER_M * path_m, 0.5 * DRIFT_PER_M * path_m, 0.0]) @ T_world
        descriptor = SalsaDescriptor(np.zeros(256, np.float32), keypoints.astype(np.float32), fpfh_features(keypoints, radius_m=1.5))
        keyframe = Keyframe(id_, float(id_), T_odom, points.astype(np.float32), descriptor)
        return Scan(keyframe, T_world, self.scan_context.compute(cloud.points))


@pytest.fixture(scope="module")
def corridor():
    world = Corridor()
    database = [world.scan(k, x, 0) for k, x in enumerate(np.arange(6.0, 55.0, 2.0))]
    queries = [world.scan(100 + k, x, 1 + k % 2) for k, x in enumerate([9.0, 13.0, 25.0, 31.0, 43.0, 49.0])]
    return database, queries


def _candidates(query: Scan, database: list[Scan]) -> list[tuple[Keyframe, LoopCandidate]]:
    """Top-k Scan Context retrieval (with its yaw hint), best first, then the true nearest keyframe."""
    matches = [query.scan_context.compare(m.scan_context) for m in database]
    order = list(np.argsort([m.distance for m in matches])[:TOP_K])
    nearest = int(np.argmin([abs(m.T_world_sensor[0, 3] - query.T_world_sensor[0, 3]) for m in database]))
    if nearest not in order:
        order.append(nearest)
    return [(database[i].keyframe, LoopCandidate(query.keyframe.id, database[i].keyframe.id, rank, matches[i])) for rank, i in enumerate(order)]


def _false_loops(decisions, query: Scan, database_by_id: dict[int, Scan]) -> int:
    false = 0
    for decision in decisions:
        if decision.accepted:
            T_true = invert_transform(database_by_id[decision.candidate.match_id].T_world_sensor) @ query.T_world_sensor
            error = invert_transform(T_true) @ decision.T_match_query
            false += np.linalg.norm(error[:3, 3]) > FALSE_LOOP_M or np.degrees(rotation_angle(error)) > FALSE_LOOP_DEG
    return false


def _assert_failure_is_measured(failure):
    """A rejection names its gate, and its value lies on the failing side of the threshold."""
    assert failure is not None and np.isfinite(failure.threshold) and not np.isnan(failure.value)
    if failure.gate.startswith("min_"):
        assert failure.value < failure.threshold, failure
    else:
        assert failure.gate.startswith("max_") and failure.value >= failure.threshold, failure


def _run(verifier, corridor, with_odometry):
    database, queries = corridor
    by_id = {scan.keyframe.id: scan for scan in database}
    false = accepted = 0
    for query in queries:
        pairs = _candidates(query, database)
        odometry = query.keyframe.T_odom_sensor
        priors = [invert_transform(m.T_odom_sensor) @ odometry for m, _ in pairs] if with_odometry else None
        decisions = verifier.verify(query.keyframe, pairs, priors)
        assert len(decisions) == len(pairs)
        for decision in decisions:
            if not decision.accepted:
                _assert_failure_is_measured(decision.failure)
        false += _false_loops(decisions, query, by_id)
        accepted += sum(d.accepted for d in decisions)
    return false, accepted


@pytest.mark.parametrize("max_correction_m", [5.0, 3.0])
@pytest.mark.parametrize("make_verifier", [SalsaVerifier, IcpVerifier], ids=["salsa", "icp"])
def test_no_false_loop_passes_the_gates(corridor, make_verifier, max_correction_m):
    """Same session: odometry predicts each relative pose; default gates (5 m) and half a bay."""
    gates = IcpGatesConfig(max_correction_m=max_correction_m)
    verifier = SalsaVerifier(icp_gates=gates) if make_verifier is SalsaVerifier else IcpVerifier(gates=gates)
    false, accepted = _run(verifier, corridor, with_odometry=True)
    assert false == 0
    assert accepted >= 1  # the gates do not simply refuse everything


def test_the_corridor_is_hard_without_the_gates(corridor):
    """Geometry alone accepts bay-aliased and flipped places: the gates above keep precision."""
    verifier = IcpVerifier(gates=IcpGatesConfig(max_ambiguity_m=None, max_correction_m=None, max_correction_deg=None))
    false, _ = _run(verifier, corridor, with_odometry=True)
    assert false > 0


def test_no_false_loop_without_odometry_salsa(corridor):
    """With ``spectral_gv.nearest_score_ratio`` at 0.9 (the default until 2026-12-24) this verifier
    accepted one bay-aliased loop here, its only accepted candidate, so the ambiguity gate had
    nothing to compare it with. At the default it accepts none here: this fixture's outcome, not a
    proof that the ambiguity gate alone tells aliased bays apart."""
    false, _ = _run(SalsaVerifier(), corridor, with_odometry=False)
    assert false == 0


def test_no_false_loop_without_odometry_icp(corridor):
    false, _ = _run(IcpVerifier(), corridor, with_odometry=False)
    assert false == 0
