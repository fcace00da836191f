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
from salsa_core.io.stamps import RosTime

rclpy = pytest.importorskip("rclpy")

from salsa_core import sim  # noqa: E402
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
    """The demo drive written as a bag (clouds stamped at their first firing), and the sequence."""
    sequence = sim.simulate_sequence(simulation_preset("demo"))
    files = sim.write_sequence(sequence, tmp_path_factory.mktemp("demo"))
    return files.bag, sequence


def _stamps(received) -> np.ndarray:
    return np.array([RosTime.from_msg(r.msg.header.stamp).seconds for r in received])


def _poses(received) -> np.ndarray:
    return np.array([matrix_from_pose(r.msg.pose.pose) for r in received])


def test_simulated_drive_closes_loops_and_corrects_the_trajectory(drive, tmp_path: Path):
    bag, sequence = drive
    scans = len(sequence)
    node_log = (tmp_path / "node.log").open("w")
    parameters = {"qos_reliability": "reliable", "qos_depth": 500, "diagnostics_period_s": 0.5, "stamp_reference": "sweep_start"}
    node = spawn_loop_node(parameters, DOMAIN_ID, node_log)
    probe = NodeProbe(DOMAIN_ID)
    try:
        assert probe.wait_for_node(STARTUP_S), (tmp_path / "node.log").read_text()
        player = subprocess.run(
            [sys.executable, "-m", "salsa_ros.bag_player", str(bag), "--rate", "1.0", "--wait-for-subscribers", "1", "--delay", "1.0"],
            env=ros_environment(DOMAIN_ID), capture_output=True, text=True, timeout=600,
        )
        assert player.returncode == 0, player.stdout + player.stderr
        assert probe.wait_for(lambda: len(probe.corrected) >= scans, 120.0), (
            f"{len(probe.corrected)} of {scans} corrected odometry messages", probe.latest_diagnostics(), player.stdout + player.stderr
        )
        assert probe.wait_for(lambda: int(probe.latest_diagnostics().get("queue_depth", "1")) == 0, 60.0)
        assert probe.wait_for(lambda: probe.paths and len(probe.paths[-1].msg.poses) == int(probe.latest_diagnostics()["keyframes"]), 10.0)
        odometry, corrected = list(probe.odometry), list(probe.corrected)
        diagnostics = probe.latest_diagnostics()
    finally:
        probe.close()
        node.send_signal(signal.SIGINT)
        returncode = node.wait(timeout=120)
        node_log.close()
    log = (tmp_path / "node.log").read_text()
    assert returncode == 0, log[-3000:]

    # one corrected (and one raw) odometry per scan, stamped where the pose holds: within the sweep
    for received in (corrected, odometry):
        offsets = _stamps(received) - sequence.stamps
        assert len(received) == scans and np.all((offsets >= 0.0) & (offsets < sequence.sensor.period_s))
    assert int(diagnostics["loops_accepted"]) >= 1, diagnostics
    assert len(probe.markers[-1].msg.markers[0].points) >= 2, "the accepted loops must be drawn on ~/loop_closures"

    map_odom = np.einsum("nij,njk->nik", _poses(corrected), np.array([invert_transform(T) for T in _poses(odometry)]))
    np.testing.assert_allclose(map_odom[0], np.eye(4), atol=1e-6)
    steps = np.linalg.norm(np.diff(map_odom[:, :3, 3], axis=0), axis=1)
    assert steps.max() > MAP_ODOM_STEP_M, "map->odom never changed"
    first_jump = int(np.argmax(steps > MAP_ODOM_STEP_M)) + 1
    loop_seen = min(r.at for r in probe.markers if r.msg.markers[0].points)
    assert corrected[first_jump].at >= loop_seen - 1.0, "map->odom must not jump before a loop closes"

    path = probe.paths[-1].msg
    keyframe_stamps = np.array([RosTime.from_msg(p.header.stamp).seconds for p in path.poses])
    scan_of_keyframe = np.abs(keyframe_stamps[:, None] - _stamps(odometry)[None, :]).argmin(axis=1)
    assert np.allclose(_stamps(odometry)[scan_of_keyframe], keyframe_stamps, atol=1e-6), "keyframe stamps are odometry stamps"
    truth = sequence.trajectory.pose_at(keyframe_stamps)
    rmse_corrected = absolute_trajectory_error(truth, np.array([matrix_from_pose(p.pose) for p in path.poses])).translation_m.rmse
    rmse_odometry = absolute_trajectory_error(truth, _poses(odometry)[scan_of_keyframe]).translation_m.rmse
    print(f"keyframe ATE (SE(3)-aligned) vs ground truth: corrected {rmse_corrected:.3f} m, odometry {rmse_odometry:.3f} m")
    assert rmse_corrected < rmse_odometry, f"corrected ATE {rmse_corrected:.3f} m vs odometry {rmse_odometry:.3f} m"
