"""One-off probe: the switch teacher that takes the privileged expert's chunk only where the
causal switch (the expert re-planned on the target's forecast, counted on the forecast)
also says it sees N more step ends."""

import sys

import numpy as np

sys.path.insert(0, "docs/results/v16")
import causal_probe  # noqa: E402
from causal_probe import CausalExpert  # noqa: E402
from cosfly_sim.correction import ChunkCorrector  # noqa: E402

from cosfly_sim import env as env_mod  # noqa: E402

env_mod.TrackingEnv.reset = causal_probe.orig_reset


class AgreeCorrector(ChunkCorrector):
    def correct(self, chunk, pose, t, velocity=None):
        out = self._shifted(chunk, pose, t)
        n = self.cfg.expert_switch_steps
        pose = np.asarray(pose, np.float64)
        expert = self.planner.plan(pose, t, len(out), velocity)
        if self.seen_steps(expert, pose, t) - self.seen_steps(out, pose, t) < n:
            return out
        causal = self.causal
        c_exp = causal.plan(pose, t, len(out), velocity)
        c_corr = ChunkCorrector(causal, self.cfg)
        if c_corr.seen_steps(c_exp, pose, t) - c_corr.seen_steps(out, pose, t) >= n:
            return expert
        return out


orig_reset = causal_probe.orig_reset


def reset(self, spec):
    frames = orig_reset(self, spec)
    self.corrector = AgreeCorrector(self.expert, self.correction)
    self.corrector.causal = CausalExpert(self.expert)
    return frames


env_mod.TrackingEnv.reset = reset

if __name__ == "__main__":
    from cosfly_policy.closedloop_cli import main

    sys.exit(main(sys.argv[1:]))
