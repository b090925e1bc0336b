"""From one WaypointDelta to one absolute position + yaw target: feasibility, geofence.

``target_from_delta`` is the whole rule: refuse non-finite deltas, limit the step to what
the vehicle can fly in one decision step (cosfly_sim.limits.UAV_LIMITS through the
policy's clamp), add it to the
latest fresh pose, then clip the result into the geofence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from cosfly_sim.limits import UAV_LIMITS, UavLimits, wrap_angle


def limit_step(
    dx: float, dy: float, dz: float, dyaw: float, limits: UavLimits = UAV_LIMITS
) -> tuple[tuple[float, float, float, float], bool]:
    """Limit one decision step to what the vehicle can fly; (delta, was_limited).

    Uses the policy's kinematic-feasibility clamp (cosfly_policy.clamp) on a one-step
    chunk from hover, so the bridge and the tracker apply one rule. cosfly_policy depends
    on cosfly_sim, not the other way round, so a cosfly_sim installed alone falls back to
    the same per-step speed bounds computed here."""
    try:
        import numpy as np
        from cosfly_policy.clamp import clamp_chunk
    except ImportError:
        return _limit_step_local(dx, dy, dz, dyaw, limits)
    result = clamp_chunk(np.array([[dx, dy, dz, dyaw]], dtype=np.float64), None, limits)
    step = tuple(float(v) for v in result.chunk[0])
    wanted = (dx, dy, dz, wrap_angle(dyaw))  # wrapping a yaw change is not limiting it
    limited = any(abs(a - b) > 1e-9 for a, b in zip(step, wanted, strict=True))
    return step, limited


def _limit_step_local(
    dx: float, dy: float, dz: float, dyaw: float, limits: UavLimits
) -> tuple[tuple[float, float, float, float], bool]:
    """Per-step bounds: horizontal norm <= max_step_xy, |dz| <= max_step_z, |dyaw| <= max_step_yaw."""
    limited = False
    dyaw = wrap_angle(dyaw)
    horizontal = math.hypot(dx, dy)
    if horizontal > limits.max_step_xy:
        scale = limits.max_step_xy / horizontal
        dx, dy, limited = dx * scale, dy * scale, True
    if abs(dz) > limits.max_step_z:
        dz, limited = math.copysign(limits.max_step_z, dz), True
    if abs(dyaw) > limits.max_step_yaw:
        dyaw, limited = math.copysign(limits.max_step_yaw, dyaw), True
    return (dx, dy, dz, dyaw), limited


@dataclass(frozen=True)
class Geofence:
    """A cylinder around home (the autopilot's local origin, in map coordinates):
    horizontal radius, and altitude above home between min_alt and max_alt."""

    home_x: float = 0.0
    home_y: float = 0.0
    home_z: float = 0.0
    radius: float = 300.0
    min_alt: float = UAV_LIMITS.min_altitude
    max_alt: float = UAV_LIMITS.max_altitude

    def clip(self, x: float, y: float, z: float) -> tuple[tuple[float, float, float], bool]:
        """The nearest point inside the fence; (point, was_clipped)."""
        clipped = False
        ex, ey = x - self.home_x, y - self.home_y
        dist = math.hypot(ex, ey)
        if dist > self.radius:
            scale = self.radius / dist
            x, y, clipped = self.home_x + ex * scale, self.home_y + ey * scale, True
        alt = z - self.home_z
        if alt < self.min_alt or alt > self.max_alt:
            z, clipped = self.home_z + min(max(alt, self.min_alt), self.max_alt), True
        return (x, y, z), clipped


@dataclass(frozen=True)
class Target:
    """An absolute map-frame (ENU) position + yaw target and how it was made."""

    x: float
    y: float
    z: float
    yaw: float
    limited: bool = False  # the step was beyond the feasibility limits
    fenced: bool = False  # the target was clipped into the geofence


def target_from_delta(
    pose: tuple[float, float, float, float],
    delta: tuple[float, float, float, float],
    fence: Geofence,
    limits: UavLimits = UAV_LIMITS,
) -> Target:
    """pose: (4,) x y z yaw of a FRESH vehicle pose (map); delta: (4,) dx dy dz dyaw.

    Raises ValueError for a non-finite delta or pose: nothing non-finite goes on the wire."""
    if not all(math.isfinite(v) for v in delta):
        raise ValueError(f"non-finite waypoint delta {delta}")
    if not all(math.isfinite(v) for v in pose):
        raise ValueError(f"non-finite vehicle pose {pose}")
    (dx, dy, dz, dyaw), limited = limit_step(*delta, limits=limits)
    (x, y, z), fenced = fence.clip(pose[0] + dx, pose[1] + dy, pose[2] + dz)
    return Target(x, y, z, wrap_angle(pose[3] + dyaw), limited, fenced)
