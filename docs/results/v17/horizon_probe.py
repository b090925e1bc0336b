"""One-off probe: the switch teacher whose expert knows the target's true route only
PROBE_AHEAD_S seconds ahead, and its likeliest walk on the sidewalk graph beyond (drawn
from where it really is then); the switch counted on the same knowledge."""

import os
import sys

import numpy as np
from cosfly_sim.correction import ChunkCorrector
from cosfly_sim.expert import ExpertPlanner, ForecastPlanner
from cosfly_sim.forecast import SidewalkForecast

from cosfly_sim import env as env_mod

AHEAD = float(os.environ["PROBE_AHEAD_S"])


class PartlyKnown(ForecastPlanner):
    def observe(self, t_now):
        self._now = None
        t_known = t_now + AHEAD
        xy = ExpertPlanner.target_xy(self, t_known)
        vel = (xy - ExpertPlanner.target_xy(self, t_known - self.motion_s)) / self.motion_s
        self._ahead = self.forecast.track(xy, vel)
        self._known = t_known
        self._now = t_now

    def target_xy(self, t):
        if self._now is None or t <= self._known:
            return ExpertPlanner.target_xy(self, t)
        return self._ahead(np.array([t - self._known]))[0]


orig_reset = env_mod.TrackingEnv.reset


def reset(self, spec):
    frames = orig_reset(self, spec)
    self.corrector = ChunkCorrector(self.expert, self.correction, graph=self.world.graph)
    self.corrector.judge = PartlyKnown(self.expert, SidewalkForecast(self.world.graph), 1.0, None)
    return frames


env_mod.TrackingEnv.reset = reset

if __name__ == "__main__":
    from cosfly_policy.closedloop_cli import main

    sys.exit(main(sys.argv[1:]))
