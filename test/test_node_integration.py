"""End to end over real rclpy, three processes on loopback in a private ROS domain: `salsa play`
publishes the simulated demo drive (with revisits) at 10 Hz, loop_node runs in its own process,
and this test listens. Asserts corrected odometry for every scan, at least one loop, the
map->odom correction changing at the loop (and only there), and a corrected trajectory closer to
the ground truth than the odometry."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from salsa_core.geometry import invert_transform
from salsa_core.io.rosbag import BagWriter
from salsa_core.io.stamps import RosTime

rclpy = pytest.importorskip("rclpy")
sim = pytest.importorskip("salsa_core.sim")
if not hasattr(sim, "simulate_sequence"):
    pytest.skip("salsa_core.sim.simulate_sequence is not available yet", allow_module_level=True)

from salsa_core.eval.trajectory import absolute_trajectory_error  # noqa: E402
from salsa_core.io.bag_messages import matrix_from_pose  # noqa: E402
from salsa_core.sim.config import simulation_preset  # noqa: E402
from salsa_ros.probe import NodeProbe, ros_environment, spawn_loop_node  # noqa: E402

pytestmark = pytest.mark.slow

DOMAIN_ID = 48  # this module's private ROS domain
STARTUP_S = 120.0
MAP_ODOM_STEP_M = 0.01
"""A map->odom change larger than this between consecutive scans counts as a correction (m)."""


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """The demo drive as a bag, with its ground truth T_world_sensor per scan stamp."""
    sequence = sim.simulate_sequence(simulation_preset("demo"))
    bag = tmp_path_factory.mktemp("demo") / "demo_bag"
    stamps, truth = [], []
    with BagWriter(bag) as writer:
        for cloud, T_world_sensor in zip(sequence.clouds(), sequence.poses):
            writer.write_pointcloud("/points", cloud)
            stamps.append(round(cloud.stamp, 6))
            truth.append(T_world_sensor)
    return bag, np.asarray(stamps), np.asarray(truth)


def _poses_by_stamp(received) -> dict[float, np.ndarray]:
    return {round(RosTime.from_msg(r.msg.header.stamp).seconds, 6): matrix_from_pose(r.msg.pose.pose) for r in received}


def test_simulated_drive_closes_loops_and_corrects_the_trajectory(drive, tmp_path: Path):
    bag, stamps, truth = drive
    node_log = (tmp_path / "node.log").open("w")
    node = spawn_loop_node({"qos_reliability": "reliable", "qos_depth": 500, "diagnostics_period_s": 0.5}, DOMAIN_ID, node_log)
    probe = NodeProbe(DOMAIN_ID)
    try:
        assert probe.wait_for_node(STARTUP_S), (tmp_path / "node.log").read_text()
        player = subprocess.run(
            [sys.executable, "-m", "salsa_ros.bag_player", str(bag), "--rate", "1.0", "--wait-for-subscribers", "1"],
            env=ros_environment(DOMAIN_ID), capture_output=True, text=True, timeout=600,
        )
        assert player.returncode == 0, player.stdout + player.stderr
        assert probe.wait_for(lambda: len(probe.corrected) >= len(stamps), 120.0), (
            f"{len(probe.corrected)} of {len(stamps)} corrected odometry messages", (tmp_path / "node.log").read_text()[-3000:]
        )
        assert probe.wait_for(lambda: int(probe.latest_diagnostics().get("queue_depth", "1")) == 0, 60.0)
        odometry = _poses_by_stamp(probe.odometry)
        corrected = _poses_by_stamp(probe.corrected)
        diagnostics = probe.latest_diagnostics()
    finally:
        probe.close()
        node.send_signal(signal.SIGINT)
        returncode = node.wait(timeout=120)
        node_log.close()
    log = (tmp_path / "node.log").read_text()
    assert returncode == 0, log[-3000:]

    assert sorted(corrected) == list(stamps), "corrected odometry must arrive for every scan"
    assert sorted(odometry) == list(stamps)
    assert int(diagnostics["loops_accepted"]) >= 1, diagnostics
    accepted_lines = probe.markers[-1].msg.markers[0].points
    assert len(accepted_lines) >= 2, "the accepted loop must be drawn on ~/loop_closures"

    map_odom = np.array([corrected[s] @ invert_transform(odometry[s]) for s in stamps])
    np.testing.assert_allclose(map_odom[0], np.eye(4), atol=1e-6)
    steps = np.linalg.norm(np.diff(map_odom[:, :3, 3], axis=0), axis=1)
    first_jump = int(np.argmax(steps > MAP_ODOM_STEP_M))
    assert steps[first_jump] > MAP_ODOM_STEP_M, "map->odom never changed"
    loop_seen = min(r.at for r in probe.markers if r.msg.markers[0].points)
    corrected_at = {round(RosTime.from_msg(r.msg.header.stamp).seconds, 6): r.at for r in probe.corrected}
    assert corrected_at[stamps[first_jump + 1]] >= loop_seen - 1.0, "map->odom must not jump before a loop closes"

    path = probe.paths[-1].msg
    keyframe_stamps = np.array([RosTime.from_msg(p.header.stamp).seconds for p in path.poses])
    nearest = np.abs(keyframe_stamps[:, None] - stamps[None, :]).argmin(axis=1)  # the scan of each keyframe
    assert np.abs(stamps[nearest] - keyframe_stamps).max() < 0.05
    final = np.array([matrix_from_pose(p.pose) for p in path.poses])
    ref = truth[nearest]
    odo = np.array([odometry[s] for s in stamps[nearest]])
    rmse_corrected = absolute_trajectory_error(ref, final).translation_m.rmse
    rmse_odometry = absolute_trajectory_error(ref, odo).translation_m.rmse
    print(f"keyframe ATE (SE(3)-aligned) vs ground truth: corrected {rmse_corrected:.3f} m, odometry {rmse_odometry:.3f} m")
    assert rmse_corrected < rmse_odometry, f"corrected RMSE {rmse_corrected:.3f} m vs odometry {rmse_odometry:.3f} m"
