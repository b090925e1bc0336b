"""REP-103 wire conventions in one place: yaw <-> quaternion and stamp <-> nanoseconds.

Pure Python (no rclpy): the tracker core, the evaluator and the message converters all take
their conversions from here. Angles are radians, yaw counter-clockwise from +x (ENU).
"""

from __future__ import annotations

import math

NS_PER_S = 1_000_000_000


def yaw_to_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """Rotation about +z by ``yaw`` rad -> (x, y, z, w)."""
    return 0.0, 0.0, math.sin(yaw / 2.0), math.cos(yaw / 2.0)


def quaternion_to_yaw(x: float, y: float, z: float, w: float) -> float:
    """Yaw (rad, in [-pi, pi]) of a quaternion; roll and pitch are ignored."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def stamp_to_ns(sec: int, nanosec: int) -> int:
    """builtin_interfaces/Time fields -> integer nanoseconds (exact, no float)."""
    return int(sec) * NS_PER_S + int(nanosec)


def ns_to_stamp(ns: int) -> tuple[int, int]:
    """Integer nanoseconds -> (sec, nanosec)."""
    return ns // NS_PER_S, ns % NS_PER_S
