"""Receding-horizon controller (H_c = 1): clamp the chunk, execute only its first delta.

The policy plans H_a = 8 steps but the vehicle flies one; at the next decision step the
policy replans from fresh observations. The controller remembers the delta it executed so
the next chunk's first step respects the acceleration bound from the UAV's current motion.
Call ``reset`` at every new episode (the UAV starts hovering).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from cosfly_sim.limits import STEP_DT, UAV_LIMITS, UavLimits

from cosfly_policy.clamp import clamp_chunk


@dataclass
class ControlStep:
    """executed: (4,) the delta to fly; chunk: (H, 4) the clamped chunk it came from;
    clamped: the clamp changed the chunk; hold: the input was unusable and ``executed`` is
    a zero delta (callers mark such decisions, e.g. visibility 0)."""

    executed: np.ndarray
    chunk: np.ndarray
    clamped: bool
    hold: bool


class RecedingHorizonController:
    def __init__(self, limits: UavLimits = UAV_LIMITS, step_dt: float = STEP_DT):
        self.limits = limits
        self.step_dt = step_dt
        self.last_executed = np.zeros(4)

    def reset(self) -> None:
        """New episode: the vehicle is at rest."""
        self.last_executed = np.zeros(4)

    def step(self, chunk: np.ndarray) -> ControlStep:
        """chunk: (H, 4) raw policy deltas -> the one delta to execute now."""
        result = clamp_chunk(chunk, self.last_executed, self.limits, self.step_dt)
        executed = result.chunk[0].copy()
        self.last_executed = executed
        return ControlStep(
            executed=executed, chunk=result.chunk, clamped=result.clamped, hold=result.nonfinite
        )

    def hold(self) -> ControlStep:
        """Execute a zero delta (a decision that could not be made) and remember it.

        A full stop from the current motion must itself respect the acceleration bound, so
        the executed delta is the clamp of zeros from the last one (it is exactly zero
        whenever the limits allow stopping within one step, as the defaults do)."""
        out = self.step(np.zeros((1, 4)))
        out.hold = True
        return out
