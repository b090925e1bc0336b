"""The expert: it succeeds on seen-test Easy episodes and its rollout is reproducible."""

from __future__ import annotations

import numpy as np
from cosfly_sim.env import TrackingEnv, expert_rollout
from cosfly_sim.suites import load_suite


def success(truths, planned_frames: int, collided: str) -> bool:
    """SR of DESIGN.md section 2: visible-frame rate over F >= 0.8, no collision, the last
    five planned frames visible (an episode that ends early fails)."""
    if collided or len(truths) < planned_frames:
        return False
    visible = np.array([t.visible for t in truths[:planned_frames]])
    return visible.mean() >= 0.8 and visible[-5:].all()


def test_expert_succeeds_on_a_sample_of_seen_easy_episodes():
    easy = load_suite("seen-test").by_grade()["Easy"]
    sample = easy[:: max(1, len(easy) // 3)][:3]
    env = TrackingEnv(render=False)
    try:
        for spec in sample:
            path, truths, collided = expert_rollout(spec, env)
            assert success(truths, spec.planned_frames, collided), spec.episode_id
            # Deterministic: the rollout reproduces the stored expert path and grade.
            np.testing.assert_allclose(path, spec.expert_path, atol=1e-3)
            occ = np.mean([t.occluded for t in truths])
            assert abs(occ - spec.occ_rate) < 1e-3
    finally:
        env.close()


def test_expert_path_recomputed_when_not_stored():
    spec = load_suite("seen-test").by_grade()["Easy"][0]
    stored = spec.expert_path
    spec.expert_path = None
    env = TrackingEnv(render=False)
    try:
        env.reset(spec)
        recomputed = env.expert_path()
        assert recomputed.shape == (spec.planned_frames, 4)
        np.testing.assert_allclose(recomputed, stored, atol=1e-3)
    finally:
        spec.expert_path = stored
        env.close()
