"""4-DoF quadrotor: waypoint-delta following under the limits of ``limits.UAV_LIMITS``,
a collision body and collision detection against all scene geometry.

A decision step hands the vehicle one world-frame delta (dx, dy, dz, dyaw). The vehicle
tracks a straight reference from its pose at the start of the step to the goal, reached
after STEP_DT, with velocity feed-forward and a position feedback term, integrated at
SUBSTEP_DT. Velocity, acceleration and yaw rate are clamped at every substep, so any
command (even one over the limits) yields a feasible motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pybullet as pb

from .limits import STEP_DT, UAV_LIMITS, UavLimits, wrap_angle
from .world.scene import BODY_MASK, GROUP_UAV

SUBSTEP_DT = 0.1
COLLISION_RADIUS = 0.45  # m, a 0.7 m quadrotor with its props
POSITION_GAIN = 1.2  # 1/s, feedback on the reference error


def clamp_delta(delta: np.ndarray, limits: UavLimits = UAV_LIMITS) -> np.ndarray:
    """Scale a (4,) delta into the per-step envelope (xy norm, |dz|, |dyaw|)."""
    d = np.asarray(delta, dtype=np.float64).copy()
    n = math.hypot(d[0], d[1])
    if n > limits.max_step_xy:
        d[:2] *= limits.max_step_xy / n
    d[2] = float(np.clip(d[2], -limits.max_step_z, limits.max_step_z))
    d[3] = float(np.clip(wrap_angle(d[3]), -limits.max_step_yaw, limits.max_step_yaw))
    return d


@dataclass
class UavState:
    position: np.ndarray  # (3,) map, m
    velocity: np.ndarray  # (3,) m/s
    yaw: float  # rad

    def pose(self) -> np.ndarray:
        return np.array([*self.position, self.yaw])


@dataclass
class WaypointFollower:
    """Tracks one decision step's delta; pure numpy, no PyBullet."""

    limits: UavLimits = UAV_LIMITS
    state: UavState = field(default_factory=lambda: UavState(np.zeros(3), np.zeros(3), 0.0))
    _start: np.ndarray = field(default_factory=lambda: np.zeros(4))
    _delta: np.ndarray = field(default_factory=lambda: np.zeros(4))
    _tau: float = 0.0

    def reset(self, pose: np.ndarray) -> None:
        pose = np.asarray(pose, dtype=np.float64)
        self.state = UavState(pose[:3].copy(), np.zeros(3), float(wrap_angle(pose[3])))
        self._start = self.state.pose()
        self._delta = np.zeros(4)
        self._tau = STEP_DT

    def command(self, delta: np.ndarray) -> np.ndarray:
        """Start a new step toward pose + delta; returns the clamped delta actually used."""
        d = clamp_delta(delta, self.limits)
        lo, hi = self.limits.min_altitude, self.limits.max_altitude
        z = self.state.position[2]
        d[2] = float(np.clip(z + d[2], lo, hi) - z)
        self._start = self.state.pose()
        self._delta = d
        self._tau = 0.0
        return d

    def substep(self, dt: float = SUBSTEP_DT) -> UavState:
        lim, s = self.limits, self.state
        frac = min(self._tau / STEP_DT, 1.0)
        ref = self._start[:3] + self._delta[:3] * frac
        feed = self._delta[:3] / STEP_DT if self._tau < STEP_DT else np.zeros(3)
        v_des = feed + POSITION_GAIN * (ref - s.position)
        # Speed limits: horizontal norm and vertical magnitude.
        n = math.hypot(v_des[0], v_des[1])
        if n > lim.max_speed_xy:
            v_des[:2] *= lim.max_speed_xy / n
        v_des[2] = float(np.clip(v_des[2], -lim.max_speed_z, lim.max_speed_z))
        # Acceleration limits on the change of velocity.
        dv = v_des - s.velocity
        n = math.hypot(dv[0], dv[1])
        if n > lim.max_accel_xy * dt:
            dv[:2] *= lim.max_accel_xy * dt / n
        dv[2] = float(np.clip(dv[2], -lim.max_accel_z * dt, lim.max_accel_z * dt))
        s.velocity = s.velocity + dv
        s.position = s.position + s.velocity * dt
        s.position[2] = float(np.clip(s.position[2], lim.min_altitude, lim.max_altitude))
        # Yaw follows its linear reference under the yaw-rate limit.
        self._tau += dt
        yaw_ref = self._start[3] + self._delta[3] * min(self._tau / STEP_DT, 1.0)
        rate = np.clip(wrap_angle(yaw_ref - s.yaw) / dt, -lim.max_yaw_rate, lim.max_yaw_rate)
        s.yaw = float(wrap_angle(s.yaw + rate * dt))
        return s


class UavBody:
    """The vehicle's collision sphere in PyBullet (no visual: the camera sits inside it)."""

    def __init__(self, client: int, radius: float = COLLISION_RADIUS):
        self.client = client
        self.radius = radius
        shape = pb.createCollisionShape(pb.GEOM_SPHERE, radius=radius, physicsClientId=client)
        self.body = pb.createMultiBody(0.0, shape, -1, [0, 0, -100], physicsClientId=client)
        pb.setCollisionFilterGroupMask(self.body, -1, GROUP_UAV, BODY_MASK, physicsClientId=client)

    def place(self, position: np.ndarray) -> None:
        pb.resetBasePositionAndOrientation(
            self.body, [float(v) for v in position], [0, 0, 0, 1], physicsClientId=self.client
        )

    def contacts(self, position: np.ndarray) -> list[int]:
        """Ids of bodies the sphere at ``position`` touches or penetrates."""
        self.place(position)
        r = self.radius + 0.05
        lo = [float(position[0] - r), float(position[1] - r), float(position[2] - r)]
        hi = [float(position[0] + r), float(position[1] + r), float(position[2] + r)]
        near = pb.getOverlappingObjects(lo, hi, physicsClientId=self.client) or ()
        hits = []
        for body, _ in near:
            if body == self.body or body in hits:
                continue
            if pb.getClosestPoints(self.body, body, 0.0, physicsClientId=self.client):
                hits.append(body)
        return hits


def simulate_steps(
    position: np.ndarray,
    velocity: np.ndarray,
    deltas: np.ndarray,
    limits: UavLimits = UAV_LIMITS,
    dt: float = SUBSTEP_DT,
) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised translation part of WaypointFollower for N candidate steps.

    position, velocity: (3,) shared or (N, 3) per candidate; deltas: (N, 3), already
    clamped. Returns the substep positions (N, S, 3) and the final velocities (N, 3),
    S = STEP_DT / dt. The planner uses it to check the path the vehicle will really fly,
    momentum included.
    """
    n = len(deltas)
    pos = np.array(np.broadcast_to(np.asarray(position, dtype=np.float64), (n, 3)))
    vel = np.array(np.broadcast_to(np.asarray(velocity, dtype=np.float64), (n, 3)))
    start = pos.copy()
    steps = int(round(STEP_DT / dt))
    out = np.empty((n, steps, 3))
    feed = deltas / STEP_DT
    for k in range(steps):
        tau = k * dt
        ref = start + deltas * min(tau / STEP_DT, 1.0)
        v_des = feed + POSITION_GAIN * (ref - pos)
        sp = np.hypot(v_des[:, 0], v_des[:, 1])
        scale = np.where(sp > limits.max_speed_xy, limits.max_speed_xy / np.maximum(sp, 1e-12), 1.0)
        v_des[:, :2] *= scale[:, None]
        v_des[:, 2] = np.clip(v_des[:, 2], -limits.max_speed_z, limits.max_speed_z)
        dv = v_des - vel
        a = np.hypot(dv[:, 0], dv[:, 1])
        amax = limits.max_accel_xy * dt
        scale = np.where(a > amax, amax / np.maximum(a, 1e-12), 1.0)
        dv[:, :2] *= scale[:, None]
        dv[:, 2] = np.clip(dv[:, 2], -limits.max_accel_z * dt, limits.max_accel_z * dt)
        vel = vel + dv
        pos = pos + vel * dt
        pos[:, 2] = np.clip(pos[:, 2], limits.min_altitude, limits.max_altitude)
        out[:, k] = pos
    return out, vel


def simulate_steps_from(
    positions: np.ndarray,
    velocities: np.ndarray,
    limits: UavLimits = UAV_LIMITS,
    dt: float = SUBSTEP_DT,
) -> tuple[np.ndarray, np.ndarray]:
    """A hold step (zero delta) from N states at once: positions, velocities (N, 3)."""
    return simulate_steps(positions, velocities, np.zeros((len(positions), 3)), limits, dt)
