"""Kinematic-feasibility clamp KC(.) over a waypoint-delta chunk (paper section 4.2).

A chunk is (H_a, 4) rows of dx dy dz dyaw: the UAV's world-frame displacement (m) and yaw
change (rad) over one decision step of STEP_DT seconds. Per step the clamp limits

- horizontal speed: ||(dx, dy)|| <= max_speed_xy * STEP_DT (the norm, so diagonal moves
  are not faster than straight ones);
- vertical speed:   |dz|   <= max_speed_z * STEP_DT;
- yaw rate:         |dyaw| <= max_yaw_rate * STEP_DT (after wrapping to [-pi, pi));
- acceleration between consecutive steps, horizontally ||d_k - d_{k-1}||_xy <=
  max_accel_xy * STEP_DT^2 and vertically |dz_k - dz_{k-1}| <= max_accel_z * STEP_DT^2,
  where d_{-1} is the previously executed delta (the UAV's current velocity times STEP_DT).

The limits are the simulator's (cosfly_sim.limits), so a clamped chunk is one the vehicle
can fly. A chunk with any non-finite value is replaced by a hold (all zeros) and flagged:
extrapolating from garbage is worse than stopping.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from cosfly_sim.limits import ACTION_HORIZON, STEP_DT, UAV_LIMITS, UavLimits, wrap_angle

_EPS = 1e-9


@dataclass
class ClampResult:
    """chunk: (H, 4) float64 feasible deltas; clamped: some value was changed;
    nonfinite: the input had NaN/inf and ``chunk`` is a hold (zeros)."""

    chunk: np.ndarray
    clamped: bool
    nonfinite: bool


def _limit_norm(v: np.ndarray, max_norm: float) -> np.ndarray:
    """Scale a 2-vector down to ``max_norm`` if it is longer (keeps its direction)."""
    n = float(np.hypot(v[0], v[1]))
    return v * (max_norm / n) if n > max_norm else v


def clamp_chunk(
    chunk: np.ndarray,
    prev_delta: np.ndarray | None = None,
    limits: UavLimits = UAV_LIMITS,
    step_dt: float = STEP_DT,
) -> ClampResult:
    """Make a chunk kinematically feasible.

    chunk:      (H, 4) dx dy dz dyaw per decision step (map, m and rad).
    prev_delta: (4,) the delta executed over the previous step (None or zeros at rest).
    Returns a ClampResult whose chunk is (H, 4) float64.

    Each step is first limited to the speed bounds, then moved towards the previous
    (feasible) step just far enough to respect the acceleration bound. Because both the
    previous step and the speed-limited target lie in the convex speed disc, every point
    between them does too, so the result satisfies both bounds at once.
    """
    chunk = np.asarray(chunk, dtype=np.float64)
    if chunk.ndim != 2 or chunk.shape[1] != 4:
        raise ValueError(f"chunk: expected (H, 4), got {chunk.shape}")
    if not np.all(np.isfinite(chunk)):
        return ClampResult(np.zeros_like(chunk), clamped=True, nonfinite=True)

    max_xy = limits.max_speed_xy * step_dt
    max_z = limits.max_speed_z * step_dt
    max_yaw = limits.max_yaw_rate * step_dt
    max_dv_xy = limits.max_accel_xy * step_dt * step_dt
    max_dv_z = limits.max_accel_z * step_dt * step_dt

    prev = np.zeros(4) if prev_delta is None else np.asarray(prev_delta, dtype=np.float64)
    if prev.shape != (4,) or not np.all(np.isfinite(prev)):
        prev = np.zeros(4)  # an unknown current velocity is treated as hover
    # The previous delta was itself flown under these limits; clip it in case it was
    # measured (e.g. from poses) and slightly exceeds them.
    prev_xy = _limit_norm(prev[:2], max_xy)
    prev_z = float(np.clip(prev[2], -max_z, max_z))

    out = np.empty_like(chunk)
    for k, (dx, dy, dz, dyaw) in enumerate(chunk):
        want_xy = _limit_norm(np.array([dx, dy]), max_xy)
        step_xy = prev_xy + _limit_norm(want_xy - prev_xy, max_dv_xy)

        want_z = float(np.clip(dz, -max_z, max_z))
        step_z = prev_z + float(np.clip(want_z - prev_z, -max_dv_z, max_dv_z))

        step_yaw = float(np.clip(wrap_angle(dyaw), -max_yaw, max_yaw))

        out[k] = (step_xy[0], step_xy[1], step_z, step_yaw)
        prev_xy, prev_z = step_xy, step_z

    clamped = not np.allclose(out, chunk, rtol=0.0, atol=1e-9)
    return ClampResult(out, clamped=clamped, nonfinite=False)


def check_feasible(
    chunk: np.ndarray,
    prev_delta: np.ndarray | None = None,
    limits: UavLimits = UAV_LIMITS,
    step_dt: float = STEP_DT,
    tol: float = 1e-6,
) -> list[str]:
    """Every violated bound of a chunk, as readable strings (empty when feasible)."""
    chunk = np.asarray(chunk, dtype=np.float64)
    prev = np.zeros(4) if prev_delta is None else np.asarray(prev_delta, dtype=np.float64)
    problems = []
    if not np.all(np.isfinite(chunk)):
        return ["non-finite values"]
    for k, d in enumerate(chunk):
        if np.hypot(d[0], d[1]) > limits.max_speed_xy * step_dt + tol:
            problems.append(f"step {k}: horizontal speed")
        if abs(d[2]) > limits.max_speed_z * step_dt + tol:
            problems.append(f"step {k}: vertical speed")
        if abs(d[3]) > limits.max_yaw_rate * step_dt + tol:
            problems.append(f"step {k}: yaw rate")
        if np.hypot(d[0] - prev[0], d[1] - prev[1]) > limits.max_accel_xy * step_dt**2 + tol:
            problems.append(f"step {k}: horizontal acceleration")
        if abs(d[2] - prev[2]) > limits.max_accel_z * step_dt**2 + tol:
            problems.append(f"step {k}: vertical acceleration")
        prev = d
    return problems


def hold_chunk(horizon: int = ACTION_HORIZON) -> np.ndarray:
    """(horizon, 4) zeros: stay where you are."""
    return np.zeros((horizon, 4), np.float64)
