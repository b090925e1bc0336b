"""ENU <-> NED: the one place where ROS (REP-103) and MAVLink frames meet.

ROS world frames are ENU (x east, y north, z up, yaw counter-clockwise from +x = east).
MAVLink's MAV_FRAME_LOCAL_NED is NED (x north, y east, z down, yaw clockwise from north).
Both maps are the same swap, so each function is its own inverse:

    x_ned = y_enu    y_ned = x_enu    z_ned = -z_enu    yaw_ned = pi/2 - yaw_enu (wrapped)

Only heading is converted: the 4-DoF vehicle model (and its gimbal-stabilised camera)
has no roll or pitch.
"""

from __future__ import annotations

import math

from cosfly_sim.limits import wrap_angle


def enu_to_ned(x: float, y: float, z: float, yaw: float) -> tuple[float, float, float, float]:
    """ENU position (m) and yaw (rad, CCW from east) -> NED position and yaw (CW from north)."""
    return y, x, -z, wrap_angle(math.pi / 2.0 - yaw)


def ned_to_enu(x: float, y: float, z: float, yaw: float) -> tuple[float, float, float, float]:
    """NED position (m) and yaw (rad, CW from north) -> ENU position and yaw (CCW from east)."""
    return y, x, -z, wrap_angle(math.pi / 2.0 - yaw)
