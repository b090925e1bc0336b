"""Shared helpers of the RL tests: toy start conditions and a small toy config."""

from __future__ import annotations

from cosfly_policy.rl.config import RLConfig
from cosfly_policy.rl.toy import ToySpec

SPECS = [ToySpec(seed=s, episode_id=f"toy-{s}") for s in range(6)]


def toy_config(out_dir, **kw) -> RLConfig:
    """3 groups of K=3 online rollouts + 1 expert anchor, 4 steps each, 2 iterations."""
    base = dict(out_dir=str(out_dir), env="toy", iterations=2, groups_per_iteration=3, k=3,
                sigma=0.2, lr=0.02, epochs=3, minibatch=16, kl_limit=1.0, resume=False)  # fmt: skip
    base.update(kw)
    return RLConfig(**base)
