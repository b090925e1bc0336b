"""One-off probe (not in the code): the causal expert flying every step, as `--teacher
expert`: ExpertPlanner's ForecastPlanner, its DP rebuilt at every decision on the target's
likeliest walk on the sidewalk graph (cosfly_sim/forecast.py), or on its constant-velocity
forecast with PROBE_FORECAST=velocity; PROBE_WALK_M sets how far the walk reaches (200 m;
the first draft of forecast.py walked 80 m)."""

import os
import sys

import numpy as np
from cosfly_sim.expert import ForecastPlanner
from cosfly_sim.forecast import SidewalkForecast

from cosfly_sim import env as env_mod


class ConstantVelocity:
    @staticmethod
    def track(xy, vel):
        return lambda dt: xy[None, :] + vel[None, :] * np.asarray(dt, np.float64)[:, None]


orig_reset = env_mod.TrackingEnv.reset


def reset(self, spec):
    frames = orig_reset(self, spec)
    if os.environ.get("PROBE_FORECAST", "sidewalk") == "velocity":
        forecast = ConstantVelocity()
    else:
        forecast = SidewalkForecast(
            self.world.graph, length_m=float(os.environ.get("PROBE_WALK_M", 200))
        )
    self.expert = ForecastPlanner(self.expert, forecast)
    return frames


env_mod.TrackingEnv.reset = reset

if __name__ == "__main__":
    from cosfly_policy.closedloop_cli import main

    sys.exit(main(sys.argv[1:]))
