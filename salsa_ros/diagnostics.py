"""The node's health as diagnostic_msgs/DiagnosticArray: queue depth, stage latencies, counters."""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from std_msgs.msg import Header

if TYPE_CHECKING:
    from salsa_core.pipeline import PipelineStats

STATUS_NAME = "salsa_ros: loop closure"
LATENCY_WINDOW = 200
"""Scans over which the callback latency median and p95 are taken."""


class LatencyWindow:
    """The last ``LATENCY_WINDOW`` latencies (ms) of one step; median and p95 on demand."""

    def __init__(self, size: int = LATENCY_WINDOW):
        self._values: deque[float] = deque(maxlen=size)

    def add(self, milliseconds: float) -> None:
        self._values.append(milliseconds)

    def percentile(self, q: float) -> float | None:
        """The q-th percentile (0..100) in ms, or None before the first value."""
        return float(np.percentile(self._values, q)) if self._values else None


class DiagnosticsReporter:
    """Build one DiagnosticStatus per period: ERROR while the keyframe worker has stopped for good
    (no loops until ``~/reset``), WARN when scans were skipped or dropped or keyframes dropped since
    the previous report, OK otherwise."""

    def __init__(self, hardware_id: str):
        self.hardware_id = hardware_id
        self._previous_problems: dict[str, int] = {}

    def _new_since_previous(self, name: str, count: int) -> int:
        """How many of counter ``name`` are new since the previous report; a count below the previous
        one means the counter started again (``~/reset`` made a new pipeline), so all of it is new."""
        previous = self._previous_problems.get(name, 0)
        return count - previous if count >= previous else count

    def report(
        self,
        stamp: Time,
        stats: PipelineStats,
        counters: Mapping[str, int],
        callback_ms: LatencyWindow,
        loop_ms: LatencyWindow | None = None,
    ) -> DiagnosticArray:
        """The DiagnosticArray of this period.

        Args:
            stamp: header stamp.
            stats: the pipeline's counters and per-stage median latencies (ms).
            counters: the node's scan counters (``scans_received``, ``skipped_<reason>``, ...).
            callback_ms: scan-in to odometry-out latency of the scan callback (ms).
            loop_ms: keyframe scan-in to accepted-loop-out latency (ms), when measured.
        """
        values: dict[str, str] = {
            "queue_depth": str(stats.queue_depth),
            "keyframes": str(stats.keyframes),
            "loops_accepted": str(stats.loops_accepted),
            "loops_rejected": str(stats.loops_rejected),
            "keyframes_dropped": str(stats.keyframes_dropped),
            "keyframes_as_seen": str(stats.keyframes_as_seen),
            "database_bytes_per_keyframe": f"{stats.database_bytes_per_keyframe:.0f}",
        }
        values.update({name: str(count) for name, count in sorted(counters.items())})
        for stage, ms in sorted(stats.stage_ms.items()):
            values[f"stage_ms.{stage}"] = f"{ms:.1f}"
        for name, window in (("scan_to_odometry_ms", callback_ms), ("keyframe_to_loop_ms", loop_ms)):
            for label, q in (("median", 50.0), ("p95", 95.0)):
                latency = window.percentile(q) if window is not None else None
                if latency is not None:
                    values[f"{name}.{label}"] = f"{latency:.1f}"
        problems = {name: int(count) for name, count in counters.items() if name.startswith("skipped_") or name == "scans_dropped"}
        problems["keyframes_dropped"] = stats.keyframes_dropped
        new = {name: self._new_since_previous(name, count) for name, count in problems.items()}
        new = {name: count for name, count in new.items() if count > 0}
        self._previous_problems = problems
        if stats.worker_error:
            values["worker_error"] = stats.worker_error
            level, message = DiagnosticStatus.ERROR, f"no loop closure: {stats.worker_error}; odometry goes on, call ~/reset"
        elif new:
            level = DiagnosticStatus.WARN
            message = "since the last report: " + ", ".join(f"{name} +{count}" for name, count in sorted(new.items()))
        else:
            level, message = DiagnosticStatus.OK, "running"
        status = DiagnosticStatus(
            level=level,
            name=STATUS_NAME,
            message=message,
            hardware_id=self.hardware_id,
            values=[KeyValue(key=k, value=v) for k, v in values.items()],
        )
        return DiagnosticArray(header=Header(stamp=stamp), status=[status])
