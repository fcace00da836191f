"""PoseGraph on a synthetic two-lap loop with odometry drift, true and false loop closures."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from salsa_core.config.pose_graph import ODOM_SIGMA_FIELDS, PoseGraphConfig
from salsa_core.geometry import invert_transform, make_transform, rotation_angle, yaw_matrix
from salsa_core.pose_graph import PoseGraph, PoseGraphError, PoseGraphFileError

NUM_KEYFRAMES = 150
RADIUS_M = 25.0
LAP = 78  # keyframes per lap (~2 m apart)


@dataclass
class Scenario:
    truth: list[np.ndarray]  # T_map_sensor ground truth, first = identity
    odometry: list[np.ndarray]  # drifting T_odom_sensor
    true_loops: list[tuple[int, int, np.ndarray]]  # (query, match, T_match_query)
    false_loops: list[tuple[int, int, np.ndarray]]


def make_scenario(seed: int = 0) -> Scenario:
    rng = np.random.default_rng(seed)
    truth = []
    for k in range(NUM_KEYFRAMES):
        angle = 2 * np.pi * k / LAP
        position = [RADIUS_M * np.sin(angle), RADIUS_M * (1 - np.cos(angle)), 0.5 * np.sin(3 * angle)]
        truth.append(make_transform(yaw_matrix(angle), position))
    T0 = invert_transform(truth[0])
    truth = [T0 @ T for T in truth]
    odometry = [np.eye(4)]
    for k in range(1, NUM_KEYFRAMES):
        motion = invert_transform(truth[k - 1]) @ truth[k]
        rot_noise = rng.normal(0.0, 0.002, 3) + [0.0, 0.0, 0.0015]  # yaw bias: systematic drift
        noise = make_transform(Rotation.from_rotvec(rot_noise).as_matrix(), rng.normal(0.0, 0.02, 3))
        odometry.append(odometry[-1] @ motion @ noise)
    true_loops = []
    for query in range(LAP + 2, NUM_KEYFRAMES, 8):  # second lap revisits the first
        match = query - LAP
        measured = invert_transform(truth[match]) @ truth[query]
        noise = make_transform(Rotation.from_rotvec(rng.normal(0.0, 0.005, 3)).as_matrix(), rng.normal(0.0, 0.03, 3))
        true_loops.append((query, match, measured @ noise))
    false_loops = [  # claim far-apart keyframes are 1 m apart
        (query, match, make_transform(yaw_matrix(0.3), [1.0, 0.0, 0.0]))
        for query, match in ((100, 30), (120, 60), (140, 10))
    ]
    return Scenario(truth, odometry, true_loops, false_loops)


def ate(estimates: dict[int, np.ndarray], truth: list[np.ndarray]) -> float:
    """RMS translation error (m); both trajectories start at the identity, so no alignment."""
    return float(np.sqrt(np.mean([np.sum((estimates[k][:3, 3] - truth[k][:3, 3]) ** 2) for k in estimates])))


def build(config: PoseGraphConfig, scenario: Scenario, false_loops: bool) -> PoseGraph:
    """Feed keyframes in order and each loop when its query keyframe arrives, as the pipeline does."""
    loops = scenario.true_loops + (scenario.false_loops if false_loops else [])
    by_query = {}
    for query, match, T in loops:
        by_query.setdefault(query, []).append((match, T))
    graph = PoseGraph(config)
    for k, T_odom in enumerate(scenario.odometry):
        graph.add_keyframe(k, T_odom)
        for match, T in by_query.get(k, []):
            graph.add_loop(k, match, T)
        if k in by_query:
            graph.optimize()
    return graph


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return make_scenario()


@pytest.fixture(scope="module")
def config() -> PoseGraphConfig:
    """Odometry sigmas loose enough for the scenario's strong yaw bias (0.0015 rad per keyframe, about
    4 deg per 100 m, twenty times KISS-ICP's on the simulated worlds): 0.01 rad and 0.05 m on every axis.
    With the sigmas `salsa odometry-noise` suggests for this odometry (yaw 0.0063 rad) the loops leave
    0.65 m of ATE instead of 0.48 m: a white-noise chain does not know that a bias adds up."""
    return PoseGraphConfig(**dict(zip(ODOM_SIGMA_FIELDS, [0.01] * 3 + [0.05] * 3)))


def test_odometry_only_graph_reproduces_odometry(scenario, config):
    graph = PoseGraph(config)
    for k, T in enumerate(scenario.odometry):
        graph.add_keyframe(k, T)
    estimates = graph.estimates()
    assert len(estimates) == NUM_KEYFRAMES
    for k, T in enumerate(scenario.odometry):
        np.testing.assert_allclose(estimates[k], T, atol=1e-6)
    np.testing.assert_allclose(graph.T_map_odom, np.eye(4), atol=1e-6)
    assert ate(estimates, scenario.truth) > 3.0  # the drift is real


def test_true_loops_remove_the_drift(scenario, config):
    before = ate(dict(enumerate(scenario.odometry)), scenario.truth)
    after = ate(build(config, scenario, false_loops=False).estimates(), scenario.truth)
    assert after < 0.15 * before, f"ATE {before:.2f} m -> {after:.2f} m"
    assert after < 0.5


@pytest.mark.parametrize("stiff_axis, loose_axis", [("y", "z"), ("z", "y")])
def test_odometry_sigmas_act_per_axis(stiff_axis, loose_axis):
    """A loop that disagrees with the odometry by 0.2 m along y and along z moves the keyframe
    along the axis whose odometry sigma is loose and hardly along the stiff one."""
    sigmas = {f"odom_sigma_trans_{stiff_axis}_m": 0.001, f"odom_sigma_trans_{loose_axis}_m": 1.0}
    graph = PoseGraph(PoseGraphConfig(robust_kernel="gaussian", **sigmas))
    graph.add_keyframe(0, np.eye(4))
    graph.add_keyframe(1, make_transform(None, [2.0, 0.0, 0.0]))
    graph.add_keyframe(2, make_transform(None, [4.0, 0.0, 0.0]))
    graph.add_loop(2, 0, make_transform(None, [4.0, 0.2, 0.2]))
    graph.optimize()
    moved = graph.estimates()[2][:3, 3] - [4.0, 0.0, 0.0]
    axis = {"y": 1, "z": 2}
    assert abs(moved[axis[stiff_axis]]) < 0.01
    assert moved[axis[loose_axis]] > 0.19


def test_robust_kernel_survives_false_loops(scenario, config):
    graph = build(config, scenario, false_loops=True)
    robust = ate(graph.estimates(), scenario.truth)
    gaussian = ate(build(config.model_copy(update={"robust_kernel": "gaussian"}), scenario, True).estimates(), scenario.truth)
    assert robust < 0.5, f"Cauchy ATE with false loops {robust:.2f} m"
    assert gaussian > 2.0 * robust, f"Gaussian {gaussian:.2f} m vs Cauchy {robust:.2f} m"
    residuals = {(r.query.id, r.match.id): graph.loop_residual(r.handle) for r in graph.loops}
    false_pairs = {(q, m) for q, m, _ in scenario.false_loops}
    assert min(v for p, v in residuals.items() if p in false_pairs) > 10 * max(
        v for p, v in residuals.items() if p not in false_pairs)


def test_huber_kernel_is_selectable(scenario, config):
    graph = build(config.model_copy(update={"robust_kernel": "huber"}), scenario, false_loops=False)
    assert ate(graph.estimates(), scenario.truth) < 0.5


def test_a_loop_changes_map_to_odom_but_not_odometry(scenario, config):
    graph = PoseGraph(config)
    for k in range(LAP + 3):
        graph.add_keyframe(k, scenario.odometry[k])
    odometry_before = graph.to_state()["T_odom_sensor"].copy()
    np.testing.assert_allclose(graph.T_map_odom, np.eye(4), atol=1e-6)
    query, match, T = scenario.true_loops[0]
    graph.add_loop(query, match, T)
    graph.optimize()
    correction = graph.T_map_odom
    assert np.linalg.norm(correction[:3, 3]) > 0.5 or rotation_angle(correction) > 0.01
    np.testing.assert_array_equal(graph.to_state()["T_odom_sensor"], odometry_before)
    latest = LAP + 2
    np.testing.assert_allclose(graph.T_map_sensor(latest), correction @ scenario.odometry[latest], atol=1e-9)
    # the loop now holds: the corrected query pose is where the match says it is
    predicted = invert_transform(graph.T_map_sensor(match)) @ graph.T_map_sensor(query)
    assert np.linalg.norm((invert_transform(T) @ predicted)[:3, 3]) < 0.2
    # a new keyframe starts at the corrected pose
    graph.add_keyframe(latest + 1, scenario.odometry[latest + 1])
    np.testing.assert_allclose(graph.T_map_sensor(latest + 1), correction @ scenario.odometry[latest + 1], atol=1e-3)


def test_remove_loop_restores_the_estimate(scenario, config):
    graph = build(config, scenario, false_loops=False)
    graph.optimize()
    before = graph.estimates()
    biased = invert_transform(scenario.truth[20]) @ scenario.truth[130] @ make_transform(translation=[0.3, 0.0, 0.0])
    handle = graph.add_loop(130, 20, biased)  # 3 sigma off: pulls, not rejected
    graph.optimize()
    disturbed = graph.estimates()
    assert max(np.linalg.norm(disturbed[k][:3, 3] - before[k][:3, 3]) for k in before) > 0.01
    graph.remove_loop(handle)
    graph.optimize()
    graph.optimize()
    restored = graph.estimates()
    assert max(np.linalg.norm(restored[k][:3, 3] - before[k][:3, 3]) for k in before) < 1e-3
    assert handle not in {r.handle for r in graph.loops}
    with pytest.raises(PoseGraphError, match="already removed"):
        graph.remove_loop(handle)


def test_save_load_round_trip_gives_identical_estimates(scenario, config, tmp_path):
    graph = build(config, scenario, false_loops=True)
    graph.remove_loop(graph.loops[1].handle)
    graph.optimize()
    path = graph.save(tmp_path / "graph.bin")
    loaded = PoseGraph.load(path, config)
    original, restored = graph.estimates(), loaded.estimates()
    assert restored.keys() == original.keys()
    for k in original:
        np.testing.assert_allclose(restored[k], original[k], atol=1e-9)
    np.testing.assert_allclose(loaded.T_map_odom, graph.T_map_odom, atol=1e-6)
    assert [(r.handle, r.query, r.match) for r in loaded.loops] == [(r.handle, r.query, r.match) for r in graph.loops]
    # both keep working the same way
    T = scenario.odometry[-1] @ make_transform(translation=[2.0, 0.0, 0.0])
    for g in (graph, loaded):
        g.add_keyframe(NUM_KEYFRAMES, T)
    np.testing.assert_allclose(loaded.T_map_sensor(NUM_KEYFRAMES), graph.T_map_sensor(NUM_KEYFRAMES), atol=1e-6)
    assert loaded.add_loop(NUM_KEYFRAMES, 5, np.eye(4)) == graph.add_loop(NUM_KEYFRAMES, 5, np.eye(4))


def test_second_session_floats_until_its_first_loop(scenario, config):
    graph = PoseGraph(config)
    for k in range(LAP):
        graph.add_keyframe(k, scenario.truth[k])  # session 0: a drift-free map
    # session 1 drives the same circle again; its odometry frame starts at its first pose
    T_map_odom1 = scenario.truth[LAP // 4]
    start = LAP // 4
    odom1 = [invert_transform(T_map_odom1) @ scenario.truth[start + k] for k in range(40)]
    for k, T in enumerate(odom1):
        graph.add_keyframe(k, T, session=1)
    np.testing.assert_allclose(graph.T_map_odom, np.eye(4), atol=1e-6)  # not tied to the map yet
    np.testing.assert_allclose(graph.estimates(session=1)[10], odom1[10], atol=1e-6)
    assert graph.is_anchored(0) and not graph.is_anchored(1) and not graph.is_anchored(7)
    assert graph.predicted_relative(20, start + 20, query_session=1, match_session=0) is None  # no link yet
    assert graph.predicted_relative(20, 999, query_session=1, match_session=0) is None  # not in the graph
    within = graph.predicted_relative(20, 10, query_session=1, match_session=1)
    np.testing.assert_allclose(within, invert_transform(odom1[10]) @ odom1[20], atol=1e-6)
    measured = invert_transform(scenario.truth[start + 20]) @ scenario.truth[start + 20]
    joining = graph.add_loop(20, start + 20, measured, query_session=1, match_session=0)
    assert graph.is_anchored(1)
    across = graph.predicted_relative(25, start + 10, query_session=1, match_session=0)
    np.testing.assert_allclose(across, invert_transform(scenario.truth[start + 10]) @ scenario.truth[start + 25], atol=1e-4)
    np.testing.assert_allclose(graph.T_map_odom, T_map_odom1, atol=1e-4)
    np.testing.assert_allclose(graph.correction(session=1), T_map_odom1, atol=1e-4)
    for k, T in graph.estimates(session=1).items():
        np.testing.assert_allclose(T, scenario.truth[start + k], atol=1e-4)
    for k, T in graph.estimates(session=0).items():
        np.testing.assert_allclose(T, scenario.truth[k], atol=1e-4)  # the map did not move
    # a saved map loads as another session, and a live session joins it
    merged = PoseGraph.from_state(config, graph.to_state(), session_offset=5)
    np.testing.assert_allclose(merged.correction(session=6), T_map_odom1, atol=1e-4)
    merged.add_keyframe(0, np.eye(4))  # live session 0: floats at its odometry until its first loop
    np.testing.assert_allclose(merged.T_map_odom, np.eye(4), atol=1e-6)
    assert merged.is_anchored(5) and merged.is_anchored(6) and not merged.is_anchored(0)
    merged.add_loop(0, 3, invert_transform(scenario.truth[3]) @ scenario.truth[5], match_session=5)
    np.testing.assert_allclose(merged.T_map_sensor(0), scenario.truth[5], atol=1e-4)
    # without its joining loop session 1 stays where the loop put it (its weak prior moved along)
    graph.remove_loop(joining)
    graph.optimize()
    np.testing.assert_allclose(graph.correction(session=1), T_map_odom1, atol=1e-3)


def test_damaged_file_is_refused(scenario, config, tmp_path):
    path = build(config, scenario, false_loops=False).save(tmp_path / "graph.bin")
    path.write_bytes(path.read_bytes()[:-10])
    with pytest.raises(PoseGraphFileError, match="truncated"):
        PoseGraph.load(path, config)


def test_invalid_calls_raise_clear_errors(config):
    graph = PoseGraph(config)
    graph.add_keyframe(0, np.eye(4))
    graph.add_keyframe(1, make_transform(translation=[1.0, 0.0, 0.0]))
    with pytest.raises(PoseGraphError, match="increase"):
        graph.add_keyframe(1, np.eye(4))
    with pytest.raises(PoseGraphError, match="T_odom_sensor"):
        graph.add_keyframe(2, np.ones((4, 4)))
    with pytest.raises(PoseGraphError, match="not in the graph"):
        graph.add_loop(1, 7, np.eye(4))
    with pytest.raises(PoseGraphError, match="two different"):
        graph.add_loop(1, 1, np.eye(4))
    with pytest.raises(PoseGraphError, match="6 positive"):
        graph.add_loop(1, 0, np.eye(4), sigmas=[0.1, 0.1])
    with pytest.raises(PoseGraphError, match="positive definite"):
        graph.add_loop(1, 0, np.eye(4), information=-np.eye(6))
    with pytest.raises(PoseGraphError, match="not both"):
        graph.add_loop(1, 0, np.eye(4), sigmas=[0.1] * 6, information=np.eye(6))
    with pytest.raises(PoseGraphError, match="no loop"):
        graph.remove_loop(99)
    with pytest.raises(PoseGraphError, match="lacks"):
        PoseGraph.from_state(config, {"keyframe_ids": np.zeros(1)})  # type: ignore[arg-type]
    with pytest.raises(PoseGraphFileError, match="cannot read pose graph"):
        PoseGraph.load("/nonexistent/graph.bin", config)


def test_empty_graph_has_identity_correction(config):
    graph = PoseGraph(config)
    np.testing.assert_array_equal(graph.T_map_odom, np.eye(4))
    assert graph.estimates() == {} and graph.num_keyframes == 0


@pytest.mark.parametrize(
    ("name", "value", "message"),
    [
        ("loop_information", np.zeros((1, 6, 6)), "positive definite"),  # was loaded: a loop that weighs nothing
        ("loop_information", np.full((1, 6, 6), np.nan), "finite"),
        ("loop_query_ids", np.array([9]), "not in the graph"),
        ("loop_query_ids", np.array([0]), "two different"),
        ("loop_handles", np.array([5]), "next_loop_handle"),  # add_loop would hand out 5 again
        ("keyframe_ids", np.array([0, 1, 3, 2]), "increase"),
        ("keyframe_ids", np.array([0, 1, 1, 3]), "increase"),
        ("session_ids", np.array([7]), "no session prior"),
    ],
)
def test_from_state_refuses_an_inconsistent_state_with_a_clear_error(config, name, value, message):
    graph = PoseGraph(config)
    for k in range(4):
        graph.add_keyframe(k, make_transform(translation=[2.0 * k, 0.0, 0.0]))
    graph.add_loop(3, 0, make_transform(translation=[6.2, 0.0, 0.0]))
    state = graph.to_state()
    PoseGraph.from_state(config, state)  # the state as saved loads
    with pytest.raises(PoseGraphError, match=message):
        PoseGraph.from_state(config, {**state, name: value})


@pytest.mark.parametrize("placed_before_keyframes", [True, False])
def test_a_placed_session_is_predicted_from_its_placement_and_still_joined_by_its_first_loop(scenario, config, placed_before_keyframes):
    """An operator says where session 1's odometry frame lies (0.5 m and 2 deg off the truth): its
    keyframes are drawn there and its loops to the map get a prediction, but it stays floating, so
    the first loop still places it exactly."""
    graph = PoseGraph(config)
    for k in range(LAP):
        graph.add_keyframe(k, scenario.truth[k])
    start = LAP // 4
    T_map_odom1 = scenario.truth[start]
    hint = make_transform(yaw_matrix(np.radians(2.0)), [0.5, 0.0, 0.0]) @ T_map_odom1
    odom1 = [invert_transform(T_map_odom1) @ scenario.truth[start + k] for k in range(30)]
    if placed_before_keyframes:
        graph.place_session(1, hint)
        np.testing.assert_allclose(graph.correction(1), hint)
    for k, T in enumerate(odom1):
        graph.add_keyframe(k, T, session=1)
    if not placed_before_keyframes:
        assert graph.predicted_relative(20, start + 20, query_session=1, match_session=0) is None
        graph.place_session(1, hint)
    assert graph.is_placed(1) and not graph.is_anchored(1)
    np.testing.assert_allclose(graph.correction(1), hint, atol=1e-6)
    np.testing.assert_allclose(graph.T_map_sensor(10, session=1), hint @ odom1[10], atol=1e-6)
    predicted = graph.predicted_relative(20, start + 20, query_session=1, match_session=0)
    np.testing.assert_allclose(predicted, invert_transform(scenario.truth[start + 20]) @ hint @ odom1[20], atol=1e-6)
    graph.add_loop(20, start + 20, np.eye(4), query_session=1, match_session=0)
    assert graph.is_anchored(1)
    np.testing.assert_allclose(graph.correction(1), T_map_odom1, atol=1e-4)
    with pytest.raises(PoseGraphError, match="already tied to the map frame"):
        graph.place_session(1, hint)
    with pytest.raises(PoseGraphError, match="already tied to the map frame"):
        graph.place_session(0, np.eye(4))
