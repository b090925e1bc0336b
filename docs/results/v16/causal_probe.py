"""One-off probe (not in the code): the switch teacher with a causal expert, i.e. the
expert's DP rebuilt at every decision on the target's constant-velocity forecast from its
last second (its past only), and the switch criterion scored on that forecast too."""

import sys

from cosfly_sim.correction import ChunkCorrector
from cosfly_sim.expert import ExpertPlanner

from cosfly_sim import env as env_mod


class CausalExpert(ExpertPlanner):
    def __init__(self, base, motion_s=1.0):
        self.__dict__.update(base.__dict__)
        self._now = None
        self._motion_s = motion_s

    def target_xy(self, t):
        if self._now is None or t <= self._now:
            return ExpertPlanner.target_xy(self, t)
        now = ExpertPlanner.target_xy(self, self._now)
        vel = (now - ExpertPlanner.target_xy(self, self._now - self._motion_s)) / self._motion_s
        return now + vel * (t - self._now)

    def plan(self, pose, t_now, horizon=8, velocity=None):
        self._now = t_now
        self._value = None  # rebuild on this decision's forecast
        return ExpertPlanner.plan(self, pose, t_now, horizon, velocity)


orig_reset = env_mod.TrackingEnv.reset


def reset(self, spec):
    frames = orig_reset(self, spec)
    self.corrector = ChunkCorrector(CausalExpert(self.expert), self.correction)
    return frames


env_mod.TrackingEnv.reset = reset

if __name__ == "__main__":
    from cosfly_policy.closedloop_cli import main

    sys.exit(main(sys.argv[1:]))
