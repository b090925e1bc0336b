"""Route a pure core's Python ``logging`` records into a node's ROS logger.

The cores log with ``logging`` so they stay usable without ROS; their node shells attach
this handler so the same lines appear in the ROS log (and ``ros2 run`` output).
"""

from __future__ import annotations

import logging
from typing import Any


class RosLogHandler(logging.Handler):
    """Forward records to ``node.get_logger()`` at the matching ROS level."""

    def __init__(self, node: Any):
        super().__init__()
        self.ros_logger = node.get_logger()

    def emit(self, record: logging.LogRecord) -> None:
        text = self.format(record)
        if record.levelno >= logging.ERROR:
            self.ros_logger.error(text)
        elif record.levelno >= logging.WARNING:
            self.ros_logger.warning(text)
        elif record.levelno >= logging.INFO:
            self.ros_logger.info(text)
        else:
            self.ros_logger.debug(text)


def route_to_ros(node: Any, logger_name: str, level: int = logging.INFO) -> logging.Logger:
    """Send ``logger_name``'s records (only) to the node's ROS logger."""
    logger = logging.getLogger(logger_name)
    logger.handlers[:] = [RosLogHandler(node)]
    logger.setLevel(level)
    logger.propagate = False
    return logger
