"""Spin a node shell until Ctrl-C or a shutdown.

rclpy's SIGINT handler shuts the context down from the signal; when that lands while the
executor is building its wait set, rclpy raises an RCLError ("the given context is not
valid") instead of ExternalShutdownException. That is still a clean shutdown, so the node
goes on to close what it holds and exit 0; an error while the context is still valid is
raised as before.
"""

from __future__ import annotations

from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException


def spin_until_shutdown(node: Any) -> None:
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():
            raise
