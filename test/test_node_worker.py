"""The pipeline as the node runs it (a keyframe worker thread): a stalled keyframe worker never stalls
odometry, and keyframes that overflow the bounded queue are dropped with a counter and a throttled
warning, never silently."""

from __future__ import annotations

import logging
import threading
import time

from salsa_core.config import PipelineConfig
from salsa_core.factories import make_extractor
from salsa_core.pipeline import LoopClosurePipeline
from salsa_ros.parameters import NODE_PIPELINE_DEFAULTS
from test_node_smoke import room_points, scan_at

SCANS = 12
QUEUE_SIZE = 2


class StalledExtractor:
    """The real extractor, held back until ``release`` is set (a very slow keyframe)."""

    def __init__(self, config: PipelineConfig):
        self._inner = make_extractor(config)
        self.release = threading.Event()
        self.started = threading.Event()

    def compute(self, points):
        self.started.set()
        self.release.wait(60.0)
        return self._inner.compute(points)


def test_a_stalled_worker_drops_keyframes_with_a_counter_and_one_warning(caplog):
    config = NODE_PIPELINE_DEFAULTS.model_copy(update={"queue_size": QUEUE_SIZE, "worker": "thread"})  # the stalled extractor holds Events
    config = config.model_copy(update={"keyframes": config.keyframes.model_copy(update={"min_distance_m": 0.0})})  # every scan
    assert NODE_PIPELINE_DEFAULTS.worker != "inline" and config.queue_full == "drop"
    extractor = StalledExtractor(config)
    pipeline = LoopClosurePipeline(config, extractor=extractor)
    world = room_points()
    try:
        with caplog.at_level(logging.WARNING, logger="salsa_core.pipeline"):
            pipeline.process_scan(scan_at(world, 0)[0].points, None, 100.0)
            assert extractor.started.wait(30.0)  # the worker holds keyframe 0
            callback_s = []
            for k in range(1, SCANS):
                cloud = scan_at(world, k)[0]
                t0 = time.perf_counter()
                result = pipeline.process_scan(cloud.points, None, cloud.stamp)
                callback_s.append(time.perf_counter() - t0)
                assert result.keyframe_id == k
        stats = pipeline.stats()
        assert stats.queue_depth == QUEUE_SIZE
        assert stats.keyframes_dropped == SCANS - 1 - QUEUE_SIZE
        drops = [r for r in caplog.records if "dropped keyframe" in r.getMessage()]
        assert len(drops) == 1, "repeated drops within the throttle period must give one warning"
        assert "queue_size" in drops[0].getMessage()
        assert max(callback_s) < 30.0, "odometry must not wait for the worker"
    finally:
        extractor.release.set()
        pipeline.close()
    assert pipeline.stats().keyframes == 1 + QUEUE_SIZE, "the queued keyframes are finished on close"
