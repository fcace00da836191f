"""`loop_node`: PointCloud2 in; odometry, corrected odometry, path, loop markers, map cloud, TF and diagnostics out.

A thin adapter around ``salsa_core.pipeline.LoopClosurePipeline``: the scan callback hands each
cloud to the odometry thread (``salsa_ros.scan_worker``; at most ``qos_depth`` scans wait, the oldest
is dropped and counted beyond that), which decodes it, runs odometry (the pipeline's keyframe work
runs on its worker, parameter ``worker``) and publishes odometry and TF. Services ``~/save_session``, ``~/save_map``
(the loop-corrected map cloud to ``map_pcd_file`` and the latched ``~/map``) and ``~/reset`` (std_srvs/Trigger), the diagnostics
timer, the map timer (``~/path`` and ``~/loop_closures`` once the worker has optimised a new
keyframe or decided a loop, at most once per ``map_publish_period_s``) and the ``initialpose`` subscription
(geometry_msgs/PoseWithCovarianceStamped: where the robot is in a loaded map) run in their own callback group,
so they answer while a scan is being processed.

Run: ``loop_node --ros-args --params-file config/loop_node.yaml`` (or ``ros2 run salsa_ros loop_node``).
"""

from __future__ import annotations

import logging
import signal
import threading
import time
import traceback
from collections import OrderedDict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Protocol

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Odometry, Path as PathMsg
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

from salsa_core.config import ConfigError, PipelineConfig
from salsa_core.io.pcd import write_pcd
from salsa_core.keyframe_runner import KeyframeWorkerError
from salsa_core.odometry import OdometryError
from salsa_core.pipeline import LoopClosurePipeline, PipelineStats
from salsa_core.types import LoopDecision, PointCloud, ScanResult
from salsa_ros.body_frame import BodyFrame
from salsa_ros.dds_profile import use_large_data_profile
from salsa_ros.diagnostics import DiagnosticsReporter, LatencyWindow
from salsa_ros.input_gate import Admitted, InputGate, Skipped, SkipReason
from salsa_ros.messages import (
    LoopEdge, cloud_msg, loop_line_markers, marker_array_msg, odometry_msg, path_msg, pose_matrix, time_msg, transform_stamped,
)
from salsa_ros.node_config import NodeConfig
from salsa_ros.node_parameters import NodeParameters
from salsa_ros.ros_logging import RosLogHandler, forward_python_logging, uninstall
from salsa_ros.scan_worker import ScanWorker
from salsa_ros.tf_output import TfOutput
from salsa_ros.throttle import Throttle

NODE_NAME = "loop_node"
OUTPUT_QOS_DEPTH = 10
EXECUTOR_THREADS = 3
"""Scan callback, services + timers, and the parameter services each get a thread."""
STOP_POLL_S = 0.5
KEYFRAMES_TIMED = 1000
"""Keyframes whose creation time is kept to measure keyframe-to-loop latency."""
MAP_POLL_S = 0.1
"""Period (s) of the check for worker progress; the path and markers follow each optimisation within it."""


class Pipeline(Protocol):
    """What the node needs of ``LoopClosurePipeline``."""

    def process_scan(self, points: np.ndarray, times: np.ndarray | None, stamp: float) -> ScanResult: ...
    def corrected_keyframe_poses(self) -> dict[int, np.ndarray]: ...
    def odometry_keyframe_poses(self) -> dict[int, np.ndarray]: ...
    def keyframe_stamps(self) -> dict[int, float]: ...

    def map_cloud(self, voxel_size_m: float) -> np.ndarray: ...
    def set_initial_pose(self, T_map_sensor: np.ndarray) -> None: ...
    def drain_decisions(self) -> tuple[LoopDecision, ...]: ...
    def stats(self) -> PipelineStats: ...
    def flush(self) -> None: ...
    def save(self, path) -> None: ...
    def close(self) -> None: ...


PipelineFactory = Callable[[PipelineConfig, str | None], Pipeline]


def make_pipeline(config: PipelineConfig, map_file: str | None) -> LoopClosurePipeline:
    """A new pipeline, holding the session saved in ``map_file`` when given.

    Raises:
        FileNotFoundError: ``map_file`` does not exist.
    """
    if map_file is None:
        return LoopClosurePipeline(config)
    if not Path(map_file).is_file():
        raise FileNotFoundError(f"map_file {map_file!r} not found; pass a session written by ~/save_session or leave map_file empty")
    return LoopClosurePipeline.load(map_file, config)


class LoopNode(Node):
    """The loop-closure node. See the module docstring for its interfaces.

    Attributes:
        warning_throttle: at most one warning per key per ``warn_throttle_s`` (its period follows
            that parameter); ``run`` lets the log bridge throttle the core's warnings by it too.

    Raises (constructor):
        ConfigError: a parameter is invalid (the message names it).
        FileNotFoundError: ``map_file`` is set but missing.
    """

    def __init__(self, pipeline_factory: PipelineFactory = make_pipeline, node_name: str = NODE_NAME, **node_kwargs):
        super().__init__(node_name, **node_kwargs)
        self._config = NodeParameters(self, on_change=self._on_parameters_changed)
        settings = self._config.node
        input_topic = self._resolved_input_topic(settings.input_topic)
        self._pipeline_factory = pipeline_factory
        self._pipeline_lock = threading.Lock()
        self._pipeline = pipeline_factory(self._config.pipeline, settings.map_file or None)
        self._pipeline_map_file = settings.map_file  # the session the current pipeline loaded ('' = none)
        self._body = BodyFrame(settings.T_base_sensor)
        self._closed = False
        self._gate = InputGate(settings.max_points)
        self.warning_throttle = Throttle(settings.warn_throttle_s)
        self._counters = {name: 0 for name in ("scans_received", "scans_published", "scans_clipped", "scans_dropped")}
        self._counters.update({f"skipped_{reason.value}": 0 for reason in SkipReason})
        self._callback_ms = LatencyWindow()
        self._loop_ms = LatencyWindow()
        self._keyframe_t0: OrderedDict[int, float] = OrderedDict()
        self._edges: list[LoopEdge] = []
        self._loops_lock = threading.Lock()  # _edges and _keyframe_t0: the scan callback and the map timer both use them
        self._map_published: tuple[int, int] | None = None
        self._map_throttle = Throttle(settings.map_publish_period_s)
        self._map_cloud_keyframes = 0  # keyframes in the last ~/map published
        self._map_cloud_throttle = Throttle(settings.map_cloud_period_s)
        self._diagnostics = DiagnosticsReporter(hardware_id=self.get_fully_qualified_name())

        scan_group = MutuallyExclusiveCallbackGroup()
        service_group = MutuallyExclusiveCallbackGroup()
        reliability = ReliabilityPolicy.RELIABLE if settings.qos_reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT
        cloud_qos = QoSProfile(
            history=HistoryPolicy.KEEP_LAST, depth=settings.qos_depth, reliability=reliability, durability=DurabilityPolicy.VOLATILE
        )
        latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self._odometry_pub = self.create_publisher(Odometry, "~/odometry", OUTPUT_QOS_DEPTH)
        self._corrected_pub = self.create_publisher(Odometry, "~/odometry_corrected", OUTPUT_QOS_DEPTH)
        self._path_pub = self.create_publisher(PathMsg, "~/path", latched)
        self._markers_pub = self.create_publisher(MarkerArray, "~/loop_closures", latched)
        self._map_cloud_pub = self.create_publisher(PointCloud2, "~/map", latched)
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, "/diagnostics", OUTPUT_QOS_DEPTH)
        self._tf = TfOutput(self, settings.publish_tf)
        self.create_timer(MAP_POLL_S, self._poll_map, callback_group=service_group)
        self.create_service(Trigger, "~/save_session", self._on_save, callback_group=service_group)
        self.create_service(Trigger, "~/reset", self._on_reset, callback_group=service_group)
        self.create_service(Trigger, "~/save_map", self._on_save_map, callback_group=service_group)
        self.create_timer(settings.diagnostics_period_s, self._publish_diagnostics, callback_group=service_group)
        self._scan_worker = ScanWorker(self._handle_scan, settings.qos_depth)
        self.create_subscription(PointCloud2, input_topic, self._on_cloud, cloud_qos, callback_group=scan_group)
        self.create_subscription(PoseWithCovarianceStamped, "initialpose", self._on_initial_pose, OUTPUT_QOS_DEPTH, callback_group=service_group)
        self.get_logger().info(
            f"listening on {input_topic} ({settings.qos_reliability}, depth "
            f"{settings.qos_depth}); descriptor {self._config.pipeline.descriptor}; TF backend {self._tf.backend}"
            + (f"; loaded session {settings.map_file}" if settings.map_file else "")
        )
        self._apply_configured_initial_pose()

    def _resolved_input_topic(self, topic: str) -> str:
        """``topic`` resolved against the node's namespace and remappings.

        Raises:
            ConfigError: it is not a valid ROS topic name.
        """
        try:
            return self.resolve_topic_name(topic)
        except RuntimeError as error:  # rclpy's RCLError
            reason = str(error).removeprefix("failed to resolve name: ").split(", at ")[0]
            raise ConfigError(f"input_topic {topic!r} is not a valid ROS topic name: {reason}") from None

    @property
    def settings(self) -> NodeConfig:
        """The validated node-level parameters (current values)."""
        return self._config.node

    # --- scans ----------------------------------------------------------------------------

    def _on_cloud(self, msg: PointCloud2) -> None:
        """The subscription callback: hand the scan to the odometry thread, with its arrival time."""
        self._counters["scans_received"] += 1
        dropped = self._scan_worker.submit((msg, time.perf_counter()))
        if dropped is not None:
            self._counters["scans_dropped"] += 1
            self._warn_throttled("scans_dropped", (
                f"odometry is behind: dropped the oldest waiting scan (qos_depth={self._config.node.qos_depth} scans wait at most); "
                "lower max_points or raise odometry.voxel_size_m to make each scan cheaper (qos_depth only absorbs bursts)"
            ))

    def _handle_scan(self, item: tuple[PointCloud2, float]) -> None:
        """The odometry thread's work on one scan (arrival time ``t0``, perf_counter seconds)."""
        msg, t0 = item
        try:
            self._process(msg, t0)
        except Exception as error:  # the node outlives any single bad scan; the traceback is logged
            self._skip(Skipped(SkipReason.INTERNAL_ERROR, f"{type(error).__name__}: {error}\n{traceback.format_exc()}"))

    def _process(self, msg: PointCloud2, t0: float) -> None:
        settings = self._config.node
        child = settings.base_frame or settings.sensor_frame or msg.header.frame_id.lstrip("/")  # tf2 refuses a leading '/' (ROS 1 style)
        if not child:
            self._skip(Skipped(SkipReason.MALFORMED, "cloud has an empty header.frame_id; set the driver's frame, or the sensor_frame parameter"))
            return
        if child in (settings.map_frame, settings.odom_frame):  # TF would get odom->odom, or odom->map beside map->odom
            self._skip(Skipped(
                SkipReason.MALFORMED,
                f"cloud frame {child!r} is the node's map_frame or odom_frame; subscribe to the LiDAR driver's own cloud "
                "(points in the sensor frame), or rename map_frame / odom_frame if the sensor frame has that name",
            ))
            return
        with self._pipeline_lock:  # from the gate until this pipeline's keyframe and loops are noted: a ~/reset comes before or after
            outcome = self._gate.admit(msg)
            if isinstance(outcome, Skipped):
                self._skip(outcome)
                return
            self._note_clipping(outcome)
            cloud = outcome.cloud
            try:
                result = self._pipeline.process_scan(cloud.points, cloud.times, cloud.stamp)
            except OdometryError as error:
                self._skip(Skipped(SkipReason.ODOMETRY_FAILED, f"odometry could not register the scan at {cloud.stamp:.3f} s: {error}"))
                return
            if result.keyframe_id is not None:  # at once, so its loop decisions find it whichever thread takes them
                with self._loops_lock:
                    self._keyframe_t0[result.keyframe_id] = t0
                    if len(self._keyframe_t0) > KEYFRAMES_TIMED:
                        self._keyframe_t0.popitem(last=False)
            self._note_loops(result.loops)
        stamp = msg.header.stamp if result.stamp == cloud.stamp else time_msg(result.stamp)  # the time the poses hold at
        body = self._body
        T_odom_child = body.pose(result.T_odom_sensor)
        self._odometry_pub.publish(odometry_msg(T_odom_child, stamp, settings.odom_frame, child))
        self._corrected_pub.publish(odometry_msg(body.pose(result.T_map_sensor), stamp, settings.map_frame, child))
        self._tf.send([
            transform_stamped(body.pose(result.T_map_odom), stamp, settings.map_frame, settings.odom_frame),
            transform_stamped(T_odom_child, stamp, settings.odom_frame, child),
        ])
        self._callback_ms.add((time.perf_counter() - t0) * 1e3)
        self._counters["scans_published"] += 1

    def _note_loops(self, decisions: Sequence[LoopDecision]) -> None:
        """Keep the loop edges for the markers and time the accepted ones: keyframe-to-loop latency
        runs from the arrival of the keyframe's scan to the node taking its accepted decision from
        the pipeline (ms); the markers follow within ``map_publish_period_s``."""
        now = time.perf_counter()
        with self._loops_lock:
            self._edges += [LoopEdge(d.candidate.query_id, d.candidate.match_id, d.accepted) for d in decisions]
            for decision in decisions:
                start = self._keyframe_t0.pop(decision.candidate.query_id, None) if decision.accepted else None
                if start is not None:
                    self._loop_ms.add((now - start) * 1e3)

    def _note_clipping(self, admitted: Admitted) -> None:
        if admitted.clipped_from is None:
            return
        self._counters["scans_clipped"] += 1
        self._warn_throttled("clipped", f"cloud of {admitted.clipped_from} points subsampled to max_points={self._gate.max_points}")

    def _warn_throttled(self, key: str, message: str) -> None:
        """Log ``message`` as a warning at most once per ``warn_throttle_s`` for ``key``, saying how many were held back."""
        held = self.warning_throttle.allow(key)
        if held is not None:
            self.get_logger().warning(message + (f" ({held} more since the last warning)" if held else ""))

    def _skip(self, skipped: Skipped) -> None:
        self._counters[f"skipped_{skipped.reason.value}"] += 1
        held = self.warning_throttle.allow(skipped.reason)
        if held is not None:
            suffix = f" ({held} more skipped for this reason since the last warning)" if held else ""
            if skipped.reason is SkipReason.INTERNAL_ERROR:
                self.get_logger().error(f"skipped a scan: {skipped.detail}{suffix}")
            else:
                self.get_logger().warning(f"skipped a scan: {skipped.detail}{suffix}")

    # --- map outputs (service group) ------------------------------------------------------

    def _map_state(self) -> tuple[int, int]:
        """(keyframes the worker has finished, loop edges known): the path and markers change with it."""
        with self._loops_lock:
            return self._pipeline.stats().keyframes, len(self._edges)

    def _poll_map(self) -> None:
        """Publish the path and markers when the worker has optimised a keyframe or decided a loop
        since the last publication (also when no scan follows, e.g. at the end of a bag), at most
        once per ``map_publish_period_s``: both are rebuilt whole, about 40 µs per keyframe."""
        try:
            self._note_loops(self._pipeline.drain_decisions())
            if self._map_state() != self._map_published and self._map_throttle.allow("map") is not None:
                self._publish_map()
            self._publish_map_cloud_periodically()
        except KeyframeWorkerError as error:  # odometry goes on; the map outputs wait for ~/reset
            held = self.warning_throttle.allow("keyframe_worker")
            if held is not None:
                self.get_logger().error(f"{error}; odometry keeps publishing, call ~/reset to start a new keyframe worker")

    def _publish_map(self) -> None:
        self._map_published = self._map_state()
        pipeline = self._pipeline
        poses = {k: self._body.pose(T) for k, T in pipeline.corrected_keyframe_poses().items()}
        live = pipeline.odometry_keyframe_poses()
        stamps = pipeline.keyframe_stamps()
        settings = self._config.node
        stamp = self.get_clock().now().to_msg()
        self._path_pub.publish(path_msg({k: T for k, T in poses.items() if k in live}, stamps, stamp, settings.map_frame))
        with self._loops_lock:
            edges = list(self._edges)
        self._markers_pub.publish(marker_array_msg(loop_line_markers(edges, poses, settings.map_frame, settings.publish_rejected), stamp))

    def _publish_map_cloud_periodically(self) -> None:
        """Rebuild and publish ``~/map`` when ``map_cloud_period_s`` > 0, keyframes came since the last
        one, and that period has passed."""
        settings = self._config.node
        if settings.map_cloud_period_s <= 0.0 or self._pipeline.stats().keyframes == self._map_cloud_keyframes:
            return
        if self._map_cloud_throttle.allow("map_cloud") is not None:
            self._map_cloud_pub.publish(cloud_msg(self._map_cloud(settings)))

    def _map_cloud(self, settings: NodeConfig) -> PointCloud:
        """The loop-corrected map cloud of every keyframe queued so far (map frame, m), thinned to
        ``map_cloud_voxel_m``; ``_map_cloud_keyframes`` counts the keyframes it holds."""
        keyframes = self._pipeline.stats().keyframes
        points = self._body.points(self._pipeline.map_cloud(settings.map_cloud_voxel_m).astype(np.float64))
        self._map_cloud_keyframes = keyframes
        return PointCloud(points=points, stamp=self.get_clock().now().nanoseconds * 1e-9, frame_id=settings.map_frame)

    def _publish_diagnostics(self) -> None:
        stamp = self.get_clock().now().to_msg()
        report = self._diagnostics.report(stamp, self._pipeline.stats(), dict(self._counters), self._callback_ms, self._loop_ms)
        self._diagnostics_pub.publish(report)

    # --- services and parameters ----------------------------------------------------------

    def _save(self) -> str:
        path = self._config.node.session_file
        self._pipeline.save(path)
        return path

    def _on_save(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        try:  # without the pipeline lock: odometry goes on while the worker finishes its queue and writes
            path = self._save()
        except (OSError, ValueError, KeyframeWorkerError) as error:
            response.success, response.message = False, f"could not save the session: {error}"
            self.get_logger().error(response.message)
            return response
        stats = self._pipeline.stats()
        response.success, response.message = True, f"saved {stats.keyframes} keyframes to {path}"
        self.get_logger().info(response.message)
        return response

    def _on_save_map(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        """Write the loop-corrected map cloud of every keyframe queued so far to ``map_pcd_file`` and
        publish it on the latched ``~/map`` (without the pipeline lock: odometry goes on meanwhile)."""
        settings = self._config.node
        try:
            cloud = self._map_cloud(settings)
            path = write_pcd(settings.map_pcd_file, cloud)
        except (OSError, ValueError, KeyframeWorkerError) as error:
            response.success, response.message = False, f"could not save the map: {error}"
            self.get_logger().error(response.message)
            return response
        self._map_cloud_pub.publish(cloud_msg(cloud))
        response.success = True
        response.message = (
            f"saved the map of {self._pipeline.stats().keyframes} keyframes, {len(cloud.points)} points in {settings.map_frame} "
            f"({settings.map_cloud_voxel_m:g} m voxels), to {path} and published it on ~/map"
        )
        self.get_logger().info(response.message)
        return response

    def _apply_configured_initial_pose(self) -> None:
        """The ``initial_pose`` parameter, to a pipeline that has just loaded ``map_file``."""
        T_map_child = self._config.node.T_map_initial
        if T_map_child is not None:
            self._set_initial_pose(T_map_child, "the initial_pose parameter")

    def _set_initial_pose(self, T_map_child: np.ndarray, source: str) -> None:
        """Hand ``T_map_child`` (4, 4: the output child frame, base_frame or the LiDAR, in map_frame) to
        the pipeline as its sensor's pose, or say why not."""
        settings = self._config.node
        if not self._pipeline_map_file:
            self.get_logger().warning(f"ignored {source}: no map_file is loaded, and it places the live session in a loaded map")
            return
        try:
            self._pipeline.set_initial_pose(self._body.sensor_pose(T_map_child))
        except (ValueError, KeyframeWorkerError) as error:
            self.get_logger().warning(f"ignored {source}: {error}")
            return
        x, y, z = T_map_child[:3, 3]
        self.get_logger().info(
            f"{source}: ({x:.2f}, {y:.2f}, {z:.2f}) m in {settings.map_frame}; loops to the map are checked against it until one joins the drive"
        )

    def _on_initial_pose(self, msg: PoseWithCovarianceStamped) -> None:
        """``initialpose`` (RViz's "2D Pose Estimate"): where the output child frame (base_frame, or the
        LiDAR) is now in the loaded map. Until a loop joins the live session to the map, its loops to
        the map are checked against it; the covariance is not used (``icp_gates.max_correction_m`` /
        ``_deg`` are the tolerances)."""
        settings = self._config.node
        frame = msg.header.frame_id.lstrip("/")
        if frame and frame != settings.map_frame:
            self.get_logger().warning(f"ignored an initial pose in frame {frame!r}: give it in map_frame {settings.map_frame!r}")
            return
        try:
            T_map_child = pose_matrix(msg.pose.pose)
        except ValueError as error:
            self.get_logger().warning(f"ignored an initial pose: {error}")
            return
        self._set_initial_pose(T_map_child, "an initial pose on initialpose")

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response) -> Trigger.Response:
        settings = self._config.node
        try:  # made and closed outside the pipeline lock, so that odometry waits only for the swap
            pipeline = self._pipeline_factory(self._config.pipeline, settings.map_file or None)
        except (ConfigError, OSError, ValueError) as error:
            response.success, response.message = False, f"reset failed, the node goes on with the pipeline it had: {error}"
            self.get_logger().error(response.message)
            return response
        with self._pipeline_lock:
            previous, self._pipeline = self._pipeline, pipeline
            self._pipeline_map_file = settings.map_file
            self._gate.reset()
            with self._loops_lock:
                self._keyframe_t0.clear()
                self._edges = []
            self._map_cloud_keyframes = 0
        previous.close()
        self._apply_configured_initial_pose()
        try:
            self._publish_map()
        except KeyframeWorkerError as error:
            response.success, response.message = False, f"reset: the new pipeline's keyframe worker stopped: {error}"
            self.get_logger().error(response.message)
            return response
        response.success = True
        response.message = "pipeline reset with the current parameters" + (f"; reloaded {settings.map_file}" if settings.map_file else "")
        self.get_logger().info(response.message)
        return response

    def _on_parameters_changed(self, names: set[str]) -> None:
        settings = self._config.node
        self._gate.max_points = settings.max_points
        self.warning_throttle.period_s = settings.warn_throttle_s
        self._map_throttle.period_s = settings.map_publish_period_s
        self._map_cloud_throttle.period_s = settings.map_cloud_period_s
        self._body = BodyFrame(settings.T_base_sensor)
        pipeline_names = sorted(n for n in names if n not in NodeConfig.model_fields)
        if pipeline_names:
            self.get_logger().info(f"{', '.join(pipeline_names)} changed; applied to the pipeline at the next ~/reset")

    # --- lifecycle ------------------------------------------------------------------------

    def close(self) -> None:
        """Finish the waiting scans and queued keyframes, publish the final path and loop markers,
        save the session when ``save_on_shutdown``, stop the workers (idempotent)."""
        self._scan_worker.close()
        with self._pipeline_lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._pipeline.flush()
                self._note_loops(self._pipeline.drain_decisions())
                self._publish_map()
            except Exception as error:  # the shutdown goes on: save and stop the workers
                self.get_logger().error(f"the final path and loop markers are not published: {type(error).__name__}: {error}")
            if self._config.node.save_on_shutdown:
                try:
                    self.get_logger().info(f"saved the session to {self._save()}")
                except (OSError, ValueError, KeyframeWorkerError) as error:
                    self.get_logger().error(f"could not save the session on shutdown: {error}")
            self._pipeline.close()


def run(node_factory: Callable[[], LoopNode], stop: threading.Event, log_handler: RosLogHandler | None = None) -> int:
    """Spin a node on a multi-threaded executor until ``stop`` is set, then shut down in order:
    executor, its thread, the node (worker joined, session saved). Returns the exit code: 0, 2 when
    the node cannot start (bad parameters, missing or unreadable map_file), 1 when an error in a
    callback stopped the executor."""
    logger = rclpy.logging.get_logger(NODE_NAME)
    try:
        node = node_factory()
    except (ConfigError, OSError, ValueError) as error:
        logger.fatal(f"cannot start: {error}")
        return 2
    if log_handler is not None:
        log_handler.throttle = node.warning_throttle  # so a warn_throttle_s set at run time reaches the core's warnings too
    executor = MultiThreadedExecutor(num_threads=EXECUTOR_THREADS)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, name="ros-executor")
    spinner.start()
    while not stop.wait(STOP_POLL_S) and spinner.is_alive():
        pass
    failed = not stop.is_set()  # the executor ended by itself: a callback raised (its traceback is above)
    executor.shutdown()
    spinner.join()
    node.close()
    node.destroy_node()
    if failed:
        logger.fatal("the executor stopped on an error in a callback; shut down")
        return 1
    logger.info("shut down cleanly")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``loop_node`` console script; ``argv`` as ``sys.argv`` (ROS args after ``--ros-args``)."""
    profile = use_large_data_profile()
    rclpy.init(args=list(argv) if argv is not None else None, signal_handler_options=SignalHandlerOptions.NO)
    if profile is not None:
        rclpy.logging.get_logger(NODE_NAME).info(f"Fast DDS profile {profile} (clouds through shared memory); set FASTRTPS_DEFAULT_PROFILES_FILE to use your own")
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    handler = forward_python_logging(NODE_NAME, throttle_s=NodeConfig().warn_throttle_s, level=logging.INFO)
    try:
        return run(LoopNode, stop, handler)
    finally:
        uninstall(handler)
        rclpy.shutdown()


if __name__ == "__main__":
    raise SystemExit(main())
