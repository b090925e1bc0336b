"""Timing and kinematic limits shared by the simulator, the expert and the policy clamp.

This is the one place that defines them (DESIGN.md section 2, "Timing"): the UAV dynamics,
the expert planner and the policy's kinematic-feasibility clamp all import from here.
Units are SI and radians (REP-103).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

FRAME_DT = 0.5
"""Seconds of sim time between camera frames."""

FRAMES_PER_STEP = 5
"""Camera frames per decision step; the policy's K=5 input frames are one step's frames."""

STEP_DT = FRAME_DT * FRAMES_PER_STEP
"""Seconds of sim time per decision step (2.5 s)."""

HISTORY_FRAMES = 5
"""K, the number of input frames of one decision."""

ACTION_HORIZON = 8
"""H_a, the length of the predicted waypoint-delta chunk."""

STANDOFF_M = 28.0
"""d*, the stand-off distance the tracker should keep to the target."""

VISIBLE_DISTANCE_M = (2.0, 50.0)
"""Open interval of camera-target distances in which the target can count as visible."""

VIS_FRAC_VISIBLE = 0.6
"""A frame is visible only if at least this fraction of the five rays is unblocked."""

IMAGE_WIDTH = 640
IMAGE_HEIGHT = 360
BOX_GRID = 1000.0
"""Boxes are x1 y1 x2 y2 on a 0-1000 grid over the 640x360 image (Qwen's convention)."""


@dataclass(frozen=True)
class UavLimits:
    """Kinematic limits of the 4-DoF vehicle. One decision step may move at most
    ``max_speed_xy * STEP_DT`` = 5 m horizontally, ``max_speed_z * STEP_DT`` = 2 m
    vertically and ``max_yaw_rate * STEP_DT`` = 30 deg in yaw, the paper's normalisation
    scales."""

    max_speed_xy: float = 2.0  # m/s, norm of the horizontal velocity
    max_speed_z: float = 0.8  # m/s
    max_accel_xy: float = 0.8  # m/s^2
    max_accel_z: float = 0.4  # m/s^2
    max_yaw_rate: float = math.radians(12.0)  # rad/s
    min_altitude: float = 3.0  # m above ground
    max_altitude: float = 60.0  # m above ground

    @property
    def max_step_xy(self) -> float:
        return self.max_speed_xy * STEP_DT

    @property
    def max_step_z(self) -> float:
        return self.max_speed_z * STEP_DT

    @property
    def max_step_yaw(self) -> float:
        return self.max_yaw_rate * STEP_DT


UAV_LIMITS = UavLimits()


def wrap_angle(angle: float) -> float:
    """Wrap an angle in radians to [-pi, pi)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi
