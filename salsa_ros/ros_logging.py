"""Forward Python ``logging`` records (salsa_core, salsa_ros) to the ROS 2 logger.

So ``ros2 run`` output, ``/rosout`` and log files show the core's messages with the node's.
Records up to WARNING are throttled per (logger, message template): a core warning that fires
on every scan appears once per period with the number held back.
"""

from __future__ import annotations

import logging

import rclpy.logging

from salsa_ros.throttle import Throttle

_ROS_LEVELS = (
    (logging.ERROR, "error"),
    (logging.WARNING, "warning"),
    (logging.INFO, "info"),
)


class RosLogHandler(logging.Handler):
    """A logging.Handler writing to ``rclpy.logging.get_logger(<prefix>.<record name>)``."""

    def __init__(self, prefix: str, throttle_s: float):
        super().__init__()
        self.prefix = prefix
        self.throttle = Throttle(throttle_s)

    def emit(self, record: logging.LogRecord) -> None:
        try:
            if record.levelno <= logging.WARNING:
                held = self.throttle.allow((record.name, record.msg))
                if held is None:
                    return
            else:
                held = 0
            message = self.format(record)
            if held:
                message += f" ({held} similar messages held back)"
            level = next((name for threshold, name in _ROS_LEVELS if record.levelno >= threshold), "debug")
            ros_logger = rclpy.logging.get_logger(f"{self.prefix}.{record.name}")
            getattr(ros_logger, level)(message)
        except Exception:
            self.handleError(record)


def forward_python_logging(prefix: str, throttle_s: float, level: int = logging.INFO) -> RosLogHandler:
    """Install a RosLogHandler on the root logger (returns it; remove it with ``uninstall``)."""
    handler = RosLogHandler(prefix, throttle_s)
    handler.setFormatter(logging.Formatter("%(message)s"))
    root = logging.getLogger()
    root.addHandler(handler)
    root.setLevel(min(root.level or level, level))
    return handler


def uninstall(handler: RosLogHandler) -> None:
    """Remove a handler installed by ``forward_python_logging``."""
    logging.getLogger().removeHandler(handler)
