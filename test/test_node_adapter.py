"""The node's adapter logic over a scripted fake pipeline, in one process: what is published when,
loop markers, TF, odometry failures and internal errors counted, parameter changes, reset, save,
and the subscription's topic and QoS."""

from __future__ import annotations

import sys
import threading
import time
import types
from pathlib import Path

import numpy as np
import pytest

from salsa_core.geometry import invert_transform, make_transform, yaw_matrix
from salsa_core.io.pcd import read_pcd
from salsa_core.io.pointcloud2 import decode_pointcloud2
from salsa_core.keyframe_runner import KeyframeWorkerError
from salsa_core.odometry import OdometryError
from salsa_core.pipeline import PipelineStats
from salsa_core.types import DescriptorMatch, LoopCandidate, LoopDecision, PointCloud, ScanResult

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticStatus  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402
from rclpy.executors import MultiThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import ReliabilityPolicy  # noqa: E402

from salsa_ros.loop_node import LoopNode, run  # noqa: E402
from salsa_ros.messages import cloud_msg  # noqa: E402
from salsa_ros.probe import NodeProbe  # noqa: E402
from salsa_ros.ros_logging import RosLogHandler  # noqa: E402

DOMAIN_ID = 46  # this module's private ROS domain
LOOP_SCAN = 6
CORRECTION = make_transform(translation=[0.0, 0.5, 0.0])


class FakePipeline:
    """Odometry moves 1 m along x per scan; every even scan is a keyframe; scan LOOP_SCAN closes
    a loop to keyframe 0 (and a rejected candidate to keyframe 2) and shifts map->odom."""

    instances: list[FakePipeline] = []
    refuse_next: Exception | None = None  # tests set it: the next pipeline cannot be made
    slow: threading.Event | None = None  # tests set it: save() and close() wait for it, as a worker finishing its queue

    def __init__(self, config, map_file):
        if FakePipeline.refuse_next is not None:
            error, FakePipeline.refuse_next = FakePipeline.refuse_next, None
            raise error
        self.config, self.map_file = config, map_file
        self.scans, self.poses, self.stamps = 0, {}, {}
        self.T_map_odom = np.eye(4)
        self.saved: list[str] = []
        self.late: list[LoopDecision] = []
        self.closed = False
        self.worker_dead = False  # tests set it: the keyframe worker process died
        self.map_voxels: list[float] = []
        self.initial_poses: list[np.ndarray] = []
        self.joined = False  # tests set it: a loop has tied the live session to the map
        FakePipeline.instances.append(self)

    def process_scan(self, points, times, stamp):
        if len(points) < 10:
            raise OdometryError(f"only {len(points)} points")
        if points[0, 0] == 999.0:
            raise RuntimeError("scripted failure")
        T_odom_sensor = make_transform(translation=[float(self.scans), 0.0, 0.0])
        keyframe = self.scans if self.scans % 2 == 0 else None
        loops = ()
        if keyframe is not None:
            self.poses[keyframe], self.stamps[keyframe] = T_odom_sensor, stamp
        if self.scans == LOOP_SCAN:
            self.T_map_odom = CORRECTION
            loops = (
                LoopDecision(LoopCandidate(LOOP_SCAN, 0, 0, DescriptorMatch(0.1)), True, np.eye(4)),
                LoopDecision(LoopCandidate(LOOP_SCAN, 2, 1, DescriptorMatch(0.2)), False),
            )
        self.scans += 1
        return ScanResult(stamp, T_odom_sensor, self.T_map_odom.copy(), self.T_map_odom @ T_odom_sensor, keyframe, loops)

    def _check_worker(self):
        if self.worker_dead:
            raise KeyframeWorkerError("keyframe worker process died (exit code -9)")

    def corrected_keyframe_poses(self):
        self._check_worker()
        return {k: self.T_map_odom @ T for k, T in self.poses.items()}

    def odometry_keyframe_poses(self):
        return dict(self.poses)

    def keyframe_stamps(self):
        return dict(self.stamps)

    def map_cloud(self, voxel_size_m):
        """The 'map': one point at each corrected keyframe position; the voxel sizes asked go to ``map_voxels``."""
        self._check_worker()
        self.map_voxels.append(voxel_size_m)
        return np.array([T[:3, 3] for _, T in sorted(self.corrected_keyframe_poses().items())], dtype=np.float32).reshape(-1, 3)

    def set_initial_pose(self, T_map_sensor):
        if self.joined:
            raise ValueError("session 0 is already tied to the map frame (by the graph's first prior or a loop)")
        self.initial_poses.append(T_map_sensor)

    def drain_decisions(self):
        """Decisions the 'worker' finished after the last scan (tests append to ``late``)."""
        decisions, self.late = tuple(self.late), []
        return decisions

    def stats(self):
        return PipelineStats(
            scans=self.scans, keyframes=len(self.poses), queue_depth=0, keyframes_dropped=0, keyframes_as_seen=0, loops_accepted=1, loops_rejected=1,
            worker_error="the keyframe worker process died (exit code -9)" if self.worker_dead else "",
        )

    def flush(self):
        self._check_worker()

    def save(self, path):
        self._check_worker()
        if FakePipeline.slow is not None:
            FakePipeline.slow.wait(10.0)
        Path(path).write_text("session")
        self.saved.append(str(path))

    def close(self):
        if FakePipeline.slow is not None:
            FakePipeline.slow.wait(10.0)
        self.closed = True


def _cloud(k: int, n: int = 100, first_x: float = 1.0) -> PointCloud:
    points = np.random.default_rng(k).uniform(-10, 10, (n, 3))
    points[0, 0] = first_x
    return PointCloud(points=points, stamp=50.0 + 0.1 * k, frame_id="velodyne")


class RecordingBroadcaster:
    """Stands in for tf2_ros.TransformBroadcaster (absent from the PyPI wheels)."""

    sent: list[list] = []

    def __init__(self, node):
        RecordingBroadcaster.sent = []

    def sendTransform(self, transforms):  # noqa: N802 (tf2_ros spelling)
        RecordingBroadcaster.sent.append(list(transforms))


@pytest.fixture
def running(tmp_path: Path, monkeypatch):
    yield from _running(tmp_path, monkeypatch, ["-p", "sensor_frame:=base_link"])


@pytest.fixture
def running_with_rare_map_outputs(tmp_path: Path, monkeypatch):
    """The map outputs are republished at most every 600 s: only the first change and close() publish them."""
    yield from _running(tmp_path, monkeypatch, ["-p", "map_publish_period_s:=600.0"])


@pytest.fixture
def running_in_cloud_frames(tmp_path: Path, monkeypatch):
    """The node with the default sensor_frame: the clouds' own frame."""
    yield from _running(tmp_path, monkeypatch, [])


def _running(tmp_path: Path, monkeypatch, args: list[str]):
    FakePipeline.instances.clear()
    FakePipeline.refuse_next = None
    FakePipeline.slow = None
    monkeypatch.setitem(sys.modules, "tf2_ros", types.SimpleNamespace(TransformBroadcaster=RecordingBroadcaster))
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=DOMAIN_ID)
    node = LoopNode(
        pipeline_factory=FakePipeline,
        context=context,
        cli_args=["--ros-args", "-p", "qos_reliability:=reliable", "-p", "qos_depth:=50", "-p", f"session_file:={tmp_path / 's.bin'}",
                  "-p", "diagnostics_period_s:=0.2", *args],
    )
    executor = MultiThreadedExecutor(num_threads=3, context=context)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    probe = NodeProbe(DOMAIN_ID)
    assert probe.wait_for_node(30.0)
    assert probe.wait_for(lambda: node.count_publishers("/points") > 0, 30.0)  # the node's side of discovery too
    volatile = (node._odometry_pub, node._corrected_pub, node._diagnostics_pub)  # what they send before they match the probe is lost
    assert probe.wait_for(lambda: all(publisher.get_subscription_count() > 0 for publisher in volatile), 30.0)
    yield node, probe, tmp_path
    probe.close()
    executor.shutdown()
    spinner.join()
    node.close()
    node.destroy_node()
    rclpy.shutdown(context=context)


def test_outputs_follow_the_pipeline(running):
    node, probe, _ = running
    for k in range(LOOP_SCAN + 2):
        probe.publish(cloud_msg(_cloud(k)))
        assert probe.wait_for(lambda: len(probe.corrected) == k + 1, 5.0)
    odometry, corrected = probe.odometry[-1].msg, probe.corrected[-1].msg
    assert (odometry.header.frame_id, odometry.child_frame_id) == ("odom", "base_link")
    assert odometry.pose.pose.position.x == LOOP_SCAN + 1 and odometry.pose.pose.position.y == 0.0
    assert corrected.header.frame_id == "map" and corrected.pose.pose.position.y == 0.5  # map->odom applied
    assert probe.corrected[LOOP_SCAN - 1].msg.pose.pose.position.y == 0.0  # before the loop

    assert node._tf.backend == "tf2_ros" and len(RecordingBroadcaster.sent) == LOOP_SCAN + 2
    for k, (map_odom, odom_sensor) in enumerate(RecordingBroadcaster.sent):  # REP-105: only map->odom jumps at the loop
        assert (map_odom.header.frame_id, map_odom.child_frame_id) == ("map", "odom")
        assert (odom_sensor.header.frame_id, odom_sensor.child_frame_id) == ("odom", "base_link")
        assert map_odom.header.stamp == odom_sensor.header.stamp == probe.odometry[k].msg.header.stamp
        assert map_odom.transform.translation.y == (0.5 if k >= LOOP_SCAN else 0.0)
        assert (odom_sensor.transform.translation.x, odom_sensor.transform.translation.y) == (k, 0.0)

    assert probe.wait_for(lambda: probe.markers and probe.markers[-1].msg.markers[0].points, 5.0)
    accepted = probe.markers[-1].msg.markers[0]
    assert [(p.x, p.y) for p in accepted.points] == [(6.0, 0.5), (0.0, 0.5)]
    assert probe.markers[-1].msg.markers[1].points == [], "rejected candidates are hidden by default"
    assert probe.wait_for(lambda: probe.paths and len(probe.paths[-1].msg.poses) == 4, 5.0)
    path = probe.paths[-1].msg
    assert [p.pose.position.x for p in path.poses] == [0.0, 2.0, 4.0, 6.0]
    assert all(p.pose.position.y == 0.5 for p in path.poses) and path.poses[1].header.stamp.nanosec == 200_000_000

    assert probe.wait_for(lambda: "keyframe_to_loop_ms.median" in probe.latest_diagnostics(), 5.0)

    result = node.set_parameters([Parameter("publish_rejected", value=True)])[0]
    assert result.successful
    probe.publish(cloud_msg(_cloud(LOOP_SCAN + 2)))  # a keyframe: map outputs again, now with rejected edges
    assert probe.wait_for(lambda: probe.markers[-1].msg.markers[1].points, 5.0)
    rejected = probe.markers[-1].msg.markers[1]
    assert rejected.ns == "rejected" and [(p.x, p.y) for p in rejected.points] == [(6.0, 0.5), (2.0, 0.5)]
    assert node.set_parameters([Parameter("publish_rejected", value=False)])[0].successful
    for k in (LOOP_SCAN + 3, LOOP_SCAN + 4):  # the next keyframe: the red lines are cleared
        probe.publish(cloud_msg(_cloud(k)))
    assert probe.wait_for(lambda: probe.markers[-1].msg.markers[1].points == [], 5.0)


def test_the_child_frame_is_the_clouds_frame_without_a_leading_slash_and_a_cloud_without_one_is_skipped(running_in_cloud_frames):
    _, probe, _ = running_in_cloud_frames
    unnamed = cloud_msg(_cloud(0))
    unnamed.header.frame_id = ""
    probe.publish(unnamed)
    assert probe.wait_for(lambda: probe.latest_diagnostics().get("skipped_malformed") == "1", 5.0), probe.latest_diagnostics()
    ros1_style = cloud_msg(_cloud(1))
    ros1_style.header.frame_id = "/velodyne"
    probe.publish(ros1_style)
    assert probe.wait_for(lambda: len(probe.odometry) == 1, 5.0)
    assert probe.odometry[0].msg.child_frame_id == probe.corrected[0].msg.child_frame_id == "velodyne"
    assert RecordingBroadcaster.sent[-1][1].child_frame_id == "velodyne"
    assert len(probe.odometry) == 1 and FakePipeline.instances[-1].scans == 1, "the unnamed cloud never reached odometry"


def test_closing_the_node_publishes_the_final_path_and_markers(running_with_rare_map_outputs):
    node, probe, _ = running_with_rare_map_outputs
    for k in range(3):
        probe.publish(cloud_msg(_cloud(k)))
    assert probe.wait_for(lambda: len(probe.odometry) == 3 and probe.paths, 5.0)
    pipeline = FakePipeline.instances[-1]
    pipeline.poses[4], pipeline.stamps[4] = make_transform(translation=[4.0, 0.0, 0.0]), 50.4  # the worker finishes a keyframe
    pipeline.late.append(LoopDecision(LoopCandidate(4, 0, 0, DescriptorMatch(0.1)), True, np.eye(4)))  # and a loop
    time.sleep(0.5)
    assert len(probe.paths[-1].msg.poses) < 3, "map outputs wait for map_publish_period_s"
    node.close()
    assert probe.wait_for(lambda: len(probe.paths[-1].msg.poses) == 3, 5.0), "close() must publish the final path"
    assert probe.wait_for(lambda: probe.markers and probe.markers[-1].msg.markers and probe.markers[-1].msg.markers[0].points, 5.0)
    assert pipeline.closed
    published = len(probe.paths)
    node.close()
    time.sleep(0.3)
    assert len(probe.paths) == published, "a second close() does nothing"


def test_map_outputs_follow_the_worker_when_no_scan_follows(running):
    _, probe, _ = running
    for k in range(3):
        probe.publish(cloud_msg(_cloud(k)))
    assert probe.wait_for(lambda: probe.paths and len(probe.paths[-1].msg.poses) == 2, 5.0)
    pipeline = FakePipeline.instances[-1]
    pipeline.poses[4], pipeline.stamps[4] = make_transform(translation=[4.0, 0.0, 0.0]), 50.4  # the worker finishes a keyframe
    assert probe.wait_for(lambda: len(probe.paths[-1].msg.poses) == 3, 5.0), "a keyframe optimised after the last scan must reach ~/path"
    pipeline.late.append(LoopDecision(LoopCandidate(4, 0, 0, DescriptorMatch(0.1)), True, np.eye(4)))  # and then a loop
    assert probe.wait_for(lambda: probe.markers and [(p.x, p.y) for p in probe.markers[-1].msg.markers[0].points] == [(4.0, 0.0), (0.0, 0.0)], 5.0)
    assert len(probe.odometry) == 3


def test_map_outputs_wait_for_map_publish_period_s_and_none_is_lost(running):
    node, probe, _ = running
    assert probe.wait_for(lambda: probe.paths, 5.0)  # the empty map at start
    assert node.set_parameters([Parameter("map_publish_period_s", value=60.0)])[0].successful
    published = len(probe.paths)
    for k in range(3):
        probe.publish(cloud_msg(_cloud(k)))
    assert probe.wait_for(lambda: len(probe.odometry) == 3, 5.0)
    assert not probe.wait_for(lambda: len(probe.paths) > published, 2.0), "held back within the period"
    assert node.set_parameters([Parameter("map_publish_period_s", value=0.0)])[0].successful
    assert probe.wait_for(lambda: len(probe.paths[-1].msg.poses) == 2, 5.0), "the held-back change follows"


def test_failures_are_counted_and_the_node_goes_on(running):
    _, probe, _ = running
    probe.publish(cloud_msg(_cloud(0, n=5)))  # odometry refuses it
    probe.publish(cloud_msg(_cloud(1, first_x=999.0)))  # the pipeline raises an unexpected error
    probe.publish(cloud_msg(_cloud(2)))
    assert probe.wait_for(lambda: len(probe.odometry) == 1, 5.0)
    assert probe.wait_for(
        lambda: probe.latest_diagnostics().get("skipped_odometry_failed") == "1" and probe.latest_diagnostics().get("skipped_internal_error") == "1",
        5.0,
    ), probe.latest_diagnostics()


def test_a_dead_keyframe_worker_leaves_odometry_running_until_reset(running):
    node, probe, _ = running
    probe.publish(cloud_msg(_cloud(0)))
    assert probe.wait_for(lambda: len(probe.odometry) == 1, 5.0)
    FakePipeline.instances[-1].worker_dead = True
    for k in range(1, 4):
        probe.publish(cloud_msg(_cloud(k)))
    assert probe.wait_for(lambda: len(probe.odometry) == 4, 5.0), "odometry must go on without the keyframe worker"
    saved = probe.call("save_session")
    assert not saved.success and "died" in saved.message
    assert probe.wait_for(lambda: probe.diagnostics and probe.diagnostics[-1].msg.status[0].level == DiagnosticStatus.ERROR, 5.0)
    assert "died" in probe.latest_diagnostics()["worker_error"]
    assert probe.call("reset").success
    assert not FakePipeline.instances[-1].worker_dead
    probe.publish(cloud_msg(_cloud(4)))
    assert probe.wait_for(lambda: len(probe.odometry) == 5, 5.0)


def test_a_reset_that_cannot_make_a_pipeline_keeps_the_one_the_node_had(running):
    node, probe, _ = running
    probe.publish(cloud_msg(_cloud(0)))
    assert probe.wait_for(lambda: len(probe.odometry) == 1, 5.0)
    first = FakePipeline.instances[-1]
    FakePipeline.refuse_next = FileNotFoundError("map_file /maps/gone.salsa not found")
    reset = probe.call("reset")
    assert not reset.success and "gone.salsa" in reset.message and "goes on with the pipeline it had" in reset.message
    assert FakePipeline.instances[-1] is first and not first.closed
    for k in range(1, 3):
        probe.publish(cloud_msg(_cloud(k)))
    assert probe.wait_for(lambda: len(probe.odometry) == 3, 5.0)
    assert first.scans == 3
    assert probe.wait_for(lambda: probe.latest_diagnostics().get("scans_published") == "3", 5.0)
    assert probe.latest_diagnostics()["skipped_internal_error"] == "0"


@pytest.mark.parametrize("service", ["_on_save", "_on_reset"])
def test_odometry_goes_on_while_a_service_waits_for_the_keyframe_worker(running, service):
    """~/save_session waits for the worker to finish its queue and write; ~/reset for the old
    pipeline's worker to finish: scans keep their odometry meanwhile."""
    node, probe, _ = running
    probe.publish(cloud_msg(_cloud(0)))
    assert probe.wait_for(lambda: len(probe.odometry) == 1, 5.0)
    FakePipeline.slow = threading.Event()
    responses = []
    caller = threading.Thread(target=lambda: responses.append(getattr(node, service)(Trigger.Request(), Trigger.Response())))
    caller.start()
    try:
        for k in range(1, 4):
            probe.publish(cloud_msg(_cloud(k)))
        assert probe.wait_for(lambda: len(probe.odometry) == 4, 5.0), "odometry waited for the service"
        assert caller.is_alive() and not responses
    finally:
        FakePipeline.slow.set()
        caller.join()
    assert responses[0].success, responses[0].message


@pytest.fixture
def running_with_a_map_file(tmp_path: Path, monkeypatch):
    yield from _running(tmp_path, monkeypatch, ["-p", f"map_pcd_file:={tmp_path / 'maps' / 'site.pcd'}", "-p", "map_cloud_voxel_m:=2.0"])


def test_save_map_writes_the_corrected_map_cloud_and_publishes_it_latched(running_with_a_map_file):
    _, probe, tmp_path = running_with_a_map_file
    for k in range(LOOP_SCAN + 2):
        probe.publish(cloud_msg(_cloud(k)))
    assert probe.wait_for(lambda: len(probe.odometry) == LOOP_SCAN + 2, 5.0)
    saved = probe.call("save_map")
    path = tmp_path / "maps" / "site.pcd"
    assert saved.success and str(path) in saved.message and "~/map" in saved.message, saved.message
    pipeline = FakePipeline.instances[-1]
    assert pipeline.map_voxels == [2.0]
    expected = np.array([(k, 0.5, 0.0) for k in range(0, LOOP_SCAN + 2, 2)])  # the keyframes after the loop's 0.5 m correction
    np.testing.assert_allclose(read_pcd(path).points, expected)
    assert probe.wait_for(lambda: probe.map_clouds, 5.0)
    published = decode_pointcloud2(probe.map_clouds[-1].msg)
    assert published.frame_id == "map"
    np.testing.assert_allclose(published.points, expected)


def test_a_map_that_cannot_be_saved_is_an_answer_not_an_error(running, tmp_path):
    node, probe, _ = running
    probe.publish(cloud_msg(_cloud(0)))
    assert probe.wait_for(lambda: len(probe.odometry) == 1, 5.0)
    node.set_parameters([Parameter("map_pcd_file", value=str(tmp_path))])  # a folder: the file cannot replace it
    refused = probe.call("save_map")
    assert not refused.success and refused.message.startswith("could not save the map:"), refused.message
    FakePipeline.instances[-1].worker_dead = True
    refused = probe.call("save_map")
    assert not refused.success and "died" in refused.message, refused.message
    probe.publish(cloud_msg(_cloud(1)))
    assert probe.wait_for(lambda: len(probe.odometry) == 2, 5.0), "the node goes on"
    assert not probe.map_clouds


def test_reset_applies_changed_pipeline_parameters_and_save_writes_the_file(running):
    node, probe, tmp_path = running
    assert node.set_parameters([Parameter("odometry.voxel_size_m", value=0.25)])[0].successful
    assert FakePipeline.instances[-1].config.odometry.voxel_size_m == 1.0, "pipeline parameters wait for ~/reset"
    saved = probe.call("save_session")
    assert saved.success and (tmp_path / "s.bin").read_text() == "session"
    first = FakePipeline.instances[-1]
    reset = probe.call("reset")
    assert reset.success, reset.message
    assert first.closed and FakePipeline.instances[-1] is not first
    assert FakePipeline.instances[-1].config.odometry.voxel_size_m == 0.25
    assert probe.wait_for(lambda: probe.paths and len(probe.paths[-1].msg.poses) == 0, 5.0), "reset publishes an empty path"


def test_subscription_follows_the_topic_and_qos_parameters():
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=DOMAIN_ID)
    try:
        nodes = [
            LoopNode(pipeline_factory=FakePipeline, context=context, node_name=f"qos_{k}", cli_args=["--ros-args", *args] if args else None)
            for k, args in enumerate([(), ("-p", "qos_reliability:=reliable", "-p", "input_topic:=/velodyne_points", "-p", "qos_depth:=7")])
        ]
        (default,), (reliable,) = ([s for s in node.subscriptions if s.topic_name != "/initialpose"] for node in nodes)
        assert default.topic_name == "/points" and default.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
        assert reliable.topic_name == "/velodyne_points" and reliable.qos_profile.reliability == ReliabilityPolicy.RELIABLE
        assert reliable.qos_profile.depth == 7
        for node in nodes:
            node.close()
            node.destroy_node()
    finally:
        rclpy.shutdown(context=context)


class _StatsRaise(FakePipeline):
    """A pipeline whose diagnostics fail: the diagnostics timer's callback raises."""

    def stats(self):
        raise RuntimeError("stats are broken")


@pytest.mark.parametrize(
    ("pipeline", "args", "code"),
    [(_StatsRaise, [], 1), (FakePipeline, ["-p", "input_topic:=points 2"], 2)],
    ids=["a callback raised", "invalid input_topic"],
)
def test_run_returns_a_failing_exit_code_when_the_node_cannot_start_or_its_executor_stops(pipeline, args, code):
    """run() ends on its own (stop is never set, but a watchdog sets it after 30 s): exit 1 when an
    error in a callback stopped the executor, 2 when the node could not start."""
    rclpy.init(domain_id=DOMAIN_ID)
    stop = threading.Event()
    watchdog = threading.Timer(30.0, stop.set)
    watchdog.start()
    try:
        rc = run(lambda: LoopNode(pipeline_factory=pipeline, cli_args=["--ros-args", "-p", "diagnostics_period_s:=0.1", *args]), stop)
    finally:
        watchdog.cancel()
        rclpy.shutdown()
    assert rc == code and not stop.is_set()


def test_the_log_bridge_throttles_by_warn_throttle_s_as_it_is_set_at_run_time():
    rclpy.init(domain_id=DOMAIN_ID)
    stop, nodes = threading.Event(), []
    handler = RosLogHandler("loop_node", throttle_s=99.0)

    def start():
        nodes.append(LoopNode(pipeline_factory=FakePipeline, cli_args=["--ros-args", "-p", "warn_throttle_s:=2.5"]))
        return nodes[0]

    def set_then_stop():
        deadline = time.monotonic() + 30.0
        while handler.throttle.period_s == 99.0 and time.monotonic() < deadline:  # until run() has handed the bridge the node's throttle
            time.sleep(0.05)
        periods.append(handler.throttle.period_s)
        nodes[0].set_parameters([Parameter("warn_throttle_s", value=0.5)])
        periods.append(handler.throttle.period_s)
        stop.set()

    periods: list[float] = []
    setter = threading.Thread(target=set_then_stop)
    setter.start()
    try:
        rc = run(start, stop, handler)
    finally:
        setter.join(30.0)
        rclpy.shutdown()
    assert rc == 0 and periods == [2.5, 0.5]


def test_a_reset_while_a_scan_is_decoded_leaves_the_new_pipeline_clean(running, monkeypatch):
    """A ~/reset that comes while the odometry thread decodes and checks a scan comes before or
    after that scan as a whole: the new pipeline gets no scan checked against the old stream, so a
    source restarted with earlier stamps (a bag played again) starts it afresh."""
    node, probe, _ = running
    probe.publish(cloud_msg(_cloud(1)))
    assert probe.wait_for(lambda: len(probe.odometry) == 1, 5.0)
    first = FakePipeline.instances[-1]
    admit, resets = node._gate.admit, []

    def admit_then_reset(msg):
        outcome = admit(msg)
        if not resets:  # the reset arrives while this scan is between the gate and the pipeline
            caller = threading.Thread(target=lambda: resets.append(node._on_reset(Trigger.Request(), Trigger.Response())))
            caller.start()
            caller.join(1.0)
        return outcome

    monkeypatch.setattr(node._gate, "admit", admit_then_reset)
    probe.publish(cloud_msg(_cloud(2)))
    assert probe.wait_for(lambda: resets and len(probe.odometry) == 2, 5.0)
    assert resets[0].success, resets[0].message
    assert first.scans == 2, "the scan checked against the old stream went to the old pipeline"
    assert FakePipeline.instances[-1] is not first and FakePipeline.instances[-1].scans == 0
    probe.publish(cloud_msg(_cloud(0)))  # the source restarted: an earlier stamp, admitted after the reset
    assert probe.wait_for(lambda: len(probe.odometry) == 3, 5.0)
    assert FakePipeline.instances[-1].scans == 1


@pytest.mark.parametrize("frame", ["odom", "/map"])
def test_a_cloud_in_the_odom_or_map_frame_is_skipped_not_published_as_a_transform_to_itself(running_in_cloud_frames, frame):
    """With the default sensor_frame the child frame is the cloud's own: a cloud already in odom_frame
    or map_frame (a registered cloud, not the driver's) would give TF odom->odom or a map<->odom loop."""
    _, probe, _ = running_in_cloud_frames
    in_world_frame = cloud_msg(_cloud(0))
    in_world_frame.header.frame_id = frame
    probe.publish(in_world_frame)
    assert probe.wait_for(lambda: probe.latest_diagnostics().get("skipped_malformed") == "1", 5.0), probe.latest_diagnostics()
    probe.publish(cloud_msg(_cloud(1)))
    assert probe.wait_for(lambda: len(probe.odometry) == 1, 5.0)
    assert probe.odometry[0].msg.child_frame_id == "velodyne" and FakePipeline.instances[-1].scans == 1
    assert all(tf.child_frame_id != tf.header.frame_id for sent in RecordingBroadcaster.sent for tf in sent)


@pytest.fixture
def running_with_a_map_period(tmp_path: Path, monkeypatch):
    yield from _running(tmp_path, monkeypatch, ["-p", "map_cloud_period_s:=0.2", "-p", "map_cloud_voxel_m:=2.0"])


def test_with_a_map_cloud_period_the_map_is_published_while_keyframes_come_and_not_again_without_them(running_with_a_map_period):
    _, probe, _ = running_with_a_map_period
    pipeline = FakePipeline.instances[-1]
    for k in range(3):
        probe.publish(cloud_msg(_cloud(k)))
    assert probe.wait_for(lambda: probe.map_clouds and len(decode_pointcloud2(probe.map_clouds[-1].msg).points) == 2, 5.0)
    assert decode_pointcloud2(probe.map_clouds[-1].msg).frame_id == "map" and set(pipeline.map_voxels) == {2.0}
    built = len(pipeline.map_voxels)
    time.sleep(0.6)  # three periods without a new keyframe
    assert len(pipeline.map_voxels) == built, "no keyframe came: the map is not rebuilt"
    for k in range(3, 5):
        probe.publish(cloud_msg(_cloud(k)))
    assert probe.wait_for(lambda: len(decode_pointcloud2(probe.map_clouds[-1].msg).points) == 3, 5.0)


def test_without_a_map_cloud_period_only_save_map_builds_the_map(running):
    _, probe, _ = running
    for k in range(3):
        probe.publish(cloud_msg(_cloud(k)))
    assert probe.wait_for(lambda: len(probe.odometry) == 3, 5.0)
    time.sleep(0.3)
    assert FakePipeline.instances[-1].map_voxels == [] and not probe.map_clouds


def _initial_pose(frame_id: str, x: float, y: float, yaw_rad: float, qw: float | None = None):
    from geometry_msgs.msg import PoseWithCovarianceStamped

    msg = PoseWithCovarianceStamped()
    msg.header.frame_id = frame_id
    msg.pose.pose.position.x, msg.pose.pose.position.y = x, y
    msg.pose.pose.orientation.z = float(np.sin(yaw_rad / 2.0))
    msg.pose.pose.orientation.w = float(np.cos(yaw_rad / 2.0)) if qw is None else qw
    return msg


@pytest.fixture
def running_with_a_loaded_map(tmp_path: Path, monkeypatch):
    yield from _running(tmp_path, monkeypatch, ["-p", f"map_file:={tmp_path / 'site.salsa'}"])


def test_an_initial_pose_in_the_map_frame_goes_to_a_pipeline_with_a_loaded_map(running_with_a_loaded_map):
    node, probe, _ = running_with_a_loaded_map
    assert probe.wait_for(lambda: probe.node.count_subscribers("/initialpose") > 0, 5.0), "RViz's 2D Pose Estimate topic"
    pipeline = FakePipeline.instances[-1]
    node._on_initial_pose(_initial_pose("map", 12.5, -3.0, np.pi / 2))
    (T,) = pipeline.initial_poses
    np.testing.assert_allclose(T, make_transform(yaw_matrix(np.pi / 2), [12.5, -3.0, 0.0]), atol=1e-12)
    node._on_initial_pose(_initial_pose("/map", 1.0, 0.0, 0.0))  # a leading slash is tolerated
    assert len(pipeline.initial_poses) == 2
    node._on_initial_pose(_initial_pose("odom", 1.0, 0.0, 0.0))  # another frame: ignored
    node._on_initial_pose(_initial_pose("map", 1.0, 0.0, 0.0, qw=0.0))  # no rotation: ignored
    pipeline.joined = True
    node._on_initial_pose(_initial_pose("map", 1.0, 0.0, 0.0))  # the pipeline refuses: ignored, the node goes on
    assert len(pipeline.initial_poses) == 2
    probe.publish(cloud_msg(_cloud(0)))
    assert probe.wait_for(lambda: len(probe.odometry) == 1, 5.0)


def test_an_initial_pose_without_a_loaded_map_is_ignored(running):
    node, _, _ = running
    node._on_initial_pose(_initial_pose("map", 1.0, 0.0, 0.0))
    assert FakePipeline.instances[-1].initial_poses == []


def test_the_initial_pose_parameter_goes_to_a_pipeline_with_a_loaded_map_at_start_and_at_reset(tmp_path: Path, monkeypatch):
    runs = _running(tmp_path, monkeypatch, ["-p", f"map_file:={tmp_path / 'site.salsa'}", "-p", "initial_pose:=12.5,-3,0.5,90"])
    _, probe, _ = next(runs)
    try:
        expected = make_transform(yaw_matrix(np.pi / 2), [12.5, -3.0, 0.5])
        (at_start,) = FakePipeline.instances[-1].initial_poses
        np.testing.assert_allclose(at_start, expected, atol=1e-12)
        assert probe.call("reset").success
        (after_reset,) = FakePipeline.instances[-1].initial_poses
        np.testing.assert_allclose(after_reset, expected, atol=1e-12)
    finally:
        next(runs, None)


T_BASE_LIDAR = make_transform(yaw_matrix(np.pi / 2), [1.0, 0.0, 2.0])
"""The LiDAR 1 m ahead of the body and 2 m up, turned 90 deg left (base_to_sensor 1,0,2,0,0,90)."""


@pytest.fixture
def running_with_a_base_frame(tmp_path: Path, monkeypatch):
    yield from _running(tmp_path, monkeypatch, [
        "-p", "base_frame:=base_link", "-p", "base_to_sensor:=1,0,2,0,0,90", "-p", f"map_file:={tmp_path / 'site.salsa'}",
        "-p", f"map_pcd_file:={tmp_path / 'map.pcd'}",
    ])


def _transform_matrix(transform) -> np.ndarray:
    from salsa_ros.messages import pose_matrix
    from geometry_msgs.msg import Pose

    pose = Pose()
    pose.position.x, pose.position.y, pose.position.z = transform.translation.x, transform.translation.y, transform.translation.z
    pose.orientation = transform.rotation
    return pose_matrix(pose)


def test_with_a_base_frame_every_output_is_the_bodys(running_with_a_base_frame):
    """Odometry, corrected odometry, TF, path and map are the body's (the LiDAR's poses conjugated by
    the mounting, map points moved by it), the TF tree stays consistent, and an initial pose of the
    body reaches the pipeline as the LiDAR's."""
    from salsa_ros.messages import pose_matrix

    node, probe, tmp_path = running_with_a_base_frame
    inverse = invert_transform(T_BASE_LIDAR)
    for k in range(LOOP_SCAN + 2):
        probe.publish(cloud_msg(_cloud(k)))
    assert probe.wait_for(lambda: len(probe.corrected) == LOOP_SCAN + 2, 5.0)
    T_odom_lidar = make_transform(translation=[float(LOOP_SCAN + 1), 0.0, 0.0])  # the fake's last odometry
    odometry, corrected = probe.odometry[-1].msg, probe.corrected[-1].msg
    assert odometry.child_frame_id == corrected.child_frame_id == "base_link"
    np.testing.assert_allclose(pose_matrix(odometry.pose.pose), T_BASE_LIDAR @ T_odom_lidar @ inverse, atol=1e-9)
    np.testing.assert_allclose(pose_matrix(corrected.pose.pose), T_BASE_LIDAR @ CORRECTION @ T_odom_lidar @ inverse, atol=1e-9)
    map_odom, odom_base = RecordingBroadcaster.sent[-1]
    assert odom_base.child_frame_id == "base_link"
    chained = _transform_matrix(map_odom.transform) @ _transform_matrix(odom_base.transform)
    np.testing.assert_allclose(chained, pose_matrix(corrected.pose.pose), atol=1e-9)

    assert probe.wait_for(lambda: probe.paths and len(probe.paths[-1].msg.poses) == (LOOP_SCAN + 2) // 2, 5.0)
    first = pose_matrix(probe.paths[-1].msg.poses[0].pose)
    np.testing.assert_allclose(first, T_BASE_LIDAR @ CORRECTION @ inverse, atol=1e-9)  # keyframe 0: the LiDAR at its odometry origin

    assert probe.call("save_map").success
    lidar_map = np.array([(k, 0.5, 0.0) for k in range(0, LOOP_SCAN + 2, 2)])
    np.testing.assert_allclose(read_pcd(tmp_path / "map.pcd").points, lidar_map @ T_BASE_LIDAR[:3, :3].T + T_BASE_LIDAR[:3, 3], atol=1e-5)

    T_map_base = make_transform(yaw_matrix(0.3), [5.0, -2.0, 0.0])
    node._on_initial_pose(_initial_pose("map", 5.0, -2.0, 0.3))
    np.testing.assert_allclose(FakePipeline.instances[-1].initial_poses[-1], inverse @ T_map_base @ T_BASE_LIDAR, atol=1e-9)
