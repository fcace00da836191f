"""Message builders, diagnostics, the warning throttle and the log bridge."""

from __future__ import annotations

import logging
from types import SimpleNamespace

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus
from scipy.spatial.transform import Rotation

from salsa_core.geometry import make_transform
from salsa_ros.diagnostics import DiagnosticsReporter, LatencyWindow
from salsa_ros.messages import LoopEdge, loop_line_markers, marker_array_msg, odometry_msg, path_msg, time_msg, transform_stamped
from salsa_ros.ros_logging import RosLogHandler
from salsa_ros.throttle import Throttle


def _pose(yaw: float, x: float) -> np.ndarray:
    return make_transform(Rotation.from_euler("zyx", [yaw, 0.1, -0.2]).as_matrix(), [x, 2.0, 3.0])


def _matrix(pose) -> np.ndarray:
    q = pose.orientation
    return make_transform(Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix(), [pose.position.x, pose.position.y, pose.position.z])


def test_time_msg_splits_seconds():
    stamp = time_msg(12.25)
    assert (stamp.sec, stamp.nanosec) == (12, 250_000_000)
    assert time_msg(1.9999999999).sec == 2


def test_odometry_and_transform_carry_the_pose_and_frames():
    T = _pose(0.7, 5.0)
    msg = odometry_msg(T, time_msg(3.0), "odom", "lidar")
    assert (msg.header.frame_id, msg.child_frame_id, msg.header.stamp.sec) == ("odom", "lidar", 3)
    np.testing.assert_allclose(_matrix(msg.pose.pose), T, atol=1e-12)
    tf = transform_stamped(T, time_msg(3.0), "map", "odom")
    assert (tf.header.frame_id, tf.child_frame_id) == ("map", "odom")
    assert tf.transform.translation.x == 5.0


def test_path_is_in_id_order_with_keyframe_stamps():
    poses = {2: _pose(0.0, 2.0), 0: _pose(0.0, 0.0), 1: _pose(0.0, 1.0)}
    path = path_msg(poses, {0: 10.0, 1: 11.0}, time_msg(20.0), "map")
    assert [p.pose.position.x for p in path.poses] == [0.0, 1.0, 2.0]
    assert [p.header.stamp.sec for p in path.poses] == [10, 11, 20]
    assert path.header.frame_id == "map"


def test_loop_markers_draw_accepted_and_optionally_rejected_edges():
    poses = {k: _pose(0.0, float(k)) for k in range(4)}
    edges = [LoopEdge(3, 0, True), LoopEdge(2, 0, False), LoopEdge(9, 0, True)]  # 9: unknown keyframe
    only_accepted = marker_array_msg(loop_line_markers(edges, poses, "map", include_rejected=False), time_msg(1.0))
    assert [m.ns for m in only_accepted.markers] == ["accepted", "rejected"]
    assert [p.x for p in only_accepted.markers[0].points] == [3.0, 0.0]
    assert only_accepted.markers[1].points == [], "an empty rejected marker clears the red lines drawn while they were shown"
    both = marker_array_msg(loop_line_markers(edges, poses, "map", include_rejected=True), time_msg(1.0))
    assert both.markers[0].header.frame_id == "map" and both.markers[0].type == both.markers[0].LINE_LIST
    assert [m.ns for m in both.markers] == ["accepted", "rejected"]
    assert [p.x for p in both.markers[1].points] == [2.0, 0.0]
    assert both.markers[0].color.g > both.markers[0].color.r and both.markers[1].color.r > both.markers[1].color.g


def _stats(dropped: int = 0, worker_error: str = ""):
    return SimpleNamespace(
        queue_depth=2, keyframes=10, loops_accepted=1, loops_rejected=3, keyframes_dropped=dropped, keyframes_as_seen=4,
        stage_ms={"odometry": 55.5, "descriptor": 12.0}, database_bytes_per_keyframe=5120.4, worker_error=worker_error,
    )


def test_diagnostics_report_values_and_warn_only_on_new_problems():
    reporter = DiagnosticsReporter("/loop_node")
    latency = LatencyWindow()
    for ms in range(1, 101):
        latency.add(float(ms))
    counters = {"scans_received": 5, "skipped_empty": 1}
    first = reporter.report(time_msg(1.0), _stats(), counters, latency, LatencyWindow()).status[0]
    values = {kv.key: kv.value for kv in first.values}
    assert values["queue_depth"] == "2" and values["loops_rejected"] == "3"
    assert values["database_bytes_per_keyframe"] == "5120" and values["keyframes_as_seen"] == "4"
    assert values["stage_ms.odometry"] == "55.5" and values["skipped_empty"] == "1"
    assert float(values["scan_to_odometry_ms.median"]) == 50.5 and float(values["scan_to_odometry_ms.p95"]) > 94
    assert "keyframe_to_loop_ms.median" not in values, "no loop yet, no figure"
    assert first.level == DiagnosticStatus.WARN and "skipped_empty +1" in first.message
    second = reporter.report(time_msg(2.0), _stats(), counters, latency).status[0]
    assert second.level == DiagnosticStatus.OK
    third = reporter.report(time_msg(3.0), _stats(dropped=2), counters, latency).status[0]
    assert third.level == DiagnosticStatus.WARN and "keyframes_dropped +2" in third.message
    counters["scans_dropped"] = 3
    fourth = reporter.report(time_msg(4.0), _stats(dropped=2), counters, latency).status[0]
    assert fourth.level == DiagnosticStatus.WARN and fourth.message == "since the last report: scans_dropped +3"


def test_diagnostics_report_an_error_while_the_keyframe_worker_has_stopped():
    reporter = DiagnosticsReporter("/loop_node")
    status = reporter.report(time_msg(1.0), _stats(worker_error="the keyframe worker process died"), {}, LatencyWindow()).status[0]
    assert status.level == DiagnosticStatus.ERROR and "died" in status.message and "~/reset" in status.message
    assert {kv.key: kv.value for kv in status.values}["worker_error"] == "the keyframe worker process died"


def test_throttle_lets_one_event_per_key_and_period_through():
    now = [0.0]
    throttle = Throttle(5.0, clock=lambda: now[0])
    assert throttle.allow("a") == 0
    assert throttle.allow("a") is None and throttle.allow("a") is None
    assert throttle.allow("b") == 0
    now[0] = 5.5
    assert throttle.allow("a") == 2


def test_log_bridge_throttles_repeated_warnings(monkeypatch):
    sent = []
    fake = SimpleNamespace(**{level: (lambda m, level=level: sent.append((level, m))) for level in ("debug", "info", "warning", "error")})
    monkeypatch.setattr("rclpy.logging.get_logger", lambda name: fake)
    handler = RosLogHandler("loop_node", throttle_s=60.0)
    log = logging.getLogger("salsa_core.test_bridge")
    log.addHandler(handler)
    log.propagate = False
    try:
        for k in range(5):
            log.warning("cloud %d clipped", k)
        log.error("worker failed")
        log.error("worker failed")
    finally:
        log.removeHandler(handler)
    assert sent == [("warning", "cloud 0 clipped"), ("error", "worker failed"), ("error", "worker failed")]


def test_diagnostics_warn_about_keyframes_dropped_by_a_new_pipeline_after_reset():
    """~/reset makes a new pipeline whose keyframes_dropped starts again at 0: what it drops
    before the next report is new, even when fewer than the old pipeline had dropped."""
    reporter = DiagnosticsReporter("/loop_node")
    assert reporter.report(time_msg(1.0), _stats(dropped=5), {}, LatencyWindow()).status[0].level == DiagnosticStatus.WARN
    assert reporter.report(time_msg(2.0), _stats(dropped=5), {}, LatencyWindow()).status[0].level == DiagnosticStatus.OK
    after_reset = reporter.report(time_msg(3.0), _stats(dropped=2), {}, LatencyWindow()).status[0]
    assert after_reset.level == DiagnosticStatus.WARN and after_reset.message == "since the last report: keyframes_dropped +2"
