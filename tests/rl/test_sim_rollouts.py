"""EG-FPO on the real closed loop: a tiny CosFly-VLA in TrackingEnv (rendered), one group.

One 15-frame episode (2 decision steps), K=1 online rollout + the expert anchor; checks the
trajectories, the reward terms against the frames, that only the action expert trains,
the hot reload into the serving policy and the exported checkpoint.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from cosfly_policy.models.cosfly_vla.checkpoint import load_checkpoint
from cosfly_policy.models.cosfly_vla.configuration import CosFlyVLAConfig
from cosfly_policy.rl.actor import trainable_state
from cosfly_policy.rl.config import RLConfig
from cosfly_policy.rl.egfpo import step_reward
from cosfly_policy.rl.trainer import EGFPOTrainer
from cosfly_policy.rl.workers import InProcessPool, VLAFactory
from cosfly_sim.env import TrackingEnv
from cosfly_sim.generation import sample_spec

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def spec():
    env = TrackingEnv(render=False)
    try:
        return sample_spec(env, "test", "downtown", 0, 5, planned_frames=15)
    finally:
        env.close()


def test_one_group_in_the_simulator_trains_only_the_action_expert(spec, tmp_path):
    factory = VLAFactory(checkpoint="random", config=CosFlyVLAConfig.tiny().to_dict(), seed=0)
    cfg = RLConfig(out_dir=str(tmp_path), resume=False, iterations=1, groups_per_iteration=1,
                   k=1, lr=1e-3, sigma=0.1)  # fmt: skip
    pool = InProcessPool(factory)
    t = EGFPOTrainer(cfg, factory, [spec], pool, progress=False)
    pool.broadcast(trainable_state(t.actor), t.version)
    result = pool.collect(t.tasks(0))
    assert not result.dropped, result.errors
    online, expert = result.trajectories
    assert (online.member, online.expert, expert.member, expert.expert) == (0, False, 1, True)
    for traj in (online, expert):
        assert traj.length == 2 and traj.version == 0  # 15 frames: 2 decision steps
        assert traj.cond.shape == (2, 16, 64) and traj.actions.shape == (2, 8, 4)
        assert np.all(np.isfinite(traj.rewards))
        # each reward is eq. (rl_reward) of the logged distance and IoU, plus the success
        # bonus on the last step of a successful episode (nothing collides here)
        assert not traj.collision
        dist, iou = traj.info["distance"], traj.info["iou"]
        last = traj.length - 1
        expected = [
            float(step_reward(dist[k], iou[k], False, traj.success and k == last, cfg.reward()))
            for k in range(traj.length)
        ]
        assert traj.rewards.tolist() == pytest.approx(expected, abs=1e-5)
    assert np.all(np.isfinite(online.logp_old)) and np.all(np.isnan(expert.logp_old))
    # the episode's last frames are the expert's (the anchor ran last): distances match
    frames = pool.worker.env.frames
    assert expert.info["distance"][-1] == pytest.approx(frames[-1].truth.distance)

    before = {k: v.clone() for k, v in t.actor.model.state_dict().items()}
    stats = t.update(result.trajectories)
    assert not stats.skipped and stats.gradient_steps >= 1
    after = t.actor.model.state_dict()
    changed = [k for k in before if not torch.equal(before[k], after[k])]
    assert changed and all(k.startswith("action_expert.") for k in changed)

    # hot reload: the worker's serving policy takes the new head and the version
    pool.broadcast(trainable_state(t.actor), 1)
    served = pool.worker.actor.policy
    assert served.rl_version == 1
    for k, v in served.model.action_expert.state_dict().items():
        assert torch.equal(v, t.actor.model.action_expert.state_dict()[k])

    t.version, t.iteration = 1, 1
    t.save()
    model = load_checkpoint(tmp_path / "model")
    for k, v in model.state_dict().items():
        assert torch.equal(v, after[k])
    # The export is served from the flow mean it was trained for: any seed, same chunk.
    from cosfly_policy.policies.cosfly_vla_policy import CosFlyVLAPolicy

    a, b = (CosFlyVLAPolicy(tmp_path / "model", seed=s) for s in (0, 1))
    assert a.flow_source == "mean" and CosFlyVLAPolicy(tmp_path / "model", flow_source="noise")
    window = pool.worker.env.loop.window()
    assert np.array_equal(a.predict(window).chunk, b.predict(window).chunk)


def test_shortened_suite_episodes_keep_their_stored_expert_path_prefix():
    # RL shortens the shipped rl suite's episodes (planned_frames); their stored expert
    # paths are planned for the full length and must be cut, not rejected.
    from cosfly_policy.rl.egfpo import RewardConfig
    from cosfly_policy.rl.rollout import RolloutTask, SimRolloutEnv
    from cosfly_sim.suites import load_suite

    spec = load_suite("rl").episodes[0]
    assert spec.expert_path is not None and spec.planned_frames > 20
    env = SimRolloutEnv(RewardConfig(), render=False, planned_frames=20)
    try:
        env.reset(RolloutTask(spec, 0, 0, 0, True, 0, 0.1))
        assert env.spec.planned_frames == 20
        np.testing.assert_array_equal(env.spec.expert_path, spec.expert_path[:20])
        assert np.all(np.isfinite(env.expert_chunk()))
    finally:
        env.close()


def test_rollouts_on_the_model_view_render_only_what_the_model_consumes(spec):
    from cosfly_policy.rl.rollout import RolloutTask

    factory = VLAFactory(checkpoint="random", config=CosFlyVLAConfig.tiny().to_dict(), seed=0,
                         view="160x90")  # fmt: skip
    env = factory.build_env()
    try:
        window = env.reset(RolloutTask(spec, 0, 0, 0, False, 0, 0.1))
        assert window.frames.shape == (5, 90, 160, 3) and window.view_scale == 4
        step = env.step(np.zeros((8, 4), np.float32), None)
        assert np.isfinite(step.reward) and step.obs.frames.shape == (5, 90, 160, 3)
    finally:
        env.close()


def test_the_correction_anchor_corrects_the_policys_own_prior(spec):
    from cosfly_policy.rl.rollout import RolloutTask

    config = CosFlyVLAConfig.tiny()
    config.processing.prior = "pursuit"  # the flow expert answers a residual over the trail
    factory = VLAFactory(checkpoint="random", config=config.to_dict(), seed=0, render=False,
                         anchor="correction", anchor_overrides="keep_prior_path=true")  # fmt: skip
    env, actor = factory.build_env(), factory.build_actor()
    try:
        seen = actor.observe(env.reset(RolloutTask(spec, 0, 0, 1, True, 0, 0.1)))
        assert env.loop.env.corrector.cfg.keep_prior_path
        assert seen.prior is not None and seen.prior.shape == (8, 4)
        anchor = env.expert_chunk(seen.prior)
        np.testing.assert_array_equal(anchor, env.loop.env.corrected_chunk(seen.prior))
        assert not np.allclose(anchor, env.loop.env.expert_chunk())  # not the expert's move
    finally:
        env.close()


def test_the_export_is_served_as_rl_flew_it(tmp_path):
    """The shipped default serves its residual at half over its own prior: an RL export of it
    keeps both (and the flow mean RL optimised), or the tracker would fly another policy."""
    from cosfly_policy.models.cosfly_vla.checkpoint import read_checkpoint_config
    from cosfly_policy.policies.cosfly_vla_policy import CosFlyVLAPolicy

    factory = VLAFactory()
    actor = factory.build_actor()
    shipped = actor.model.metadata
    factory.export(actor, tmp_path / "model", {"stage": "rl", "version": 3})
    meta = read_checkpoint_config(tmp_path / "model")[1]["metadata"]
    assert meta["stage"] == "rl" and meta["version"] == 3 and meta["flow_source"] == "mean"
    assert meta["flow_steps"] == actor.flow_steps
    assert meta["residual_scale"] == shipped["residual_scale"] == 0.5
    assert meta["prior_config"] == shipped["prior_config"]
    served = CosFlyVLAPolicy(tmp_path / "model")
    assert served.residual_scale == 0.5 and served.prior.config == actor.policy.prior.config


def test_at_lr_zero_the_first_update_has_ratio_one_and_zero_kl(spec, tmp_path):
    """Issue 13's first-update check on real rollouts: the old log-probs come from the same
    forward pass the update makes, so nothing but a weight change can move the ratio."""
    factory = VLAFactory(checkpoint="random", config=CosFlyVLAConfig.tiny().to_dict(), seed=0)
    cfg = RLConfig(out_dir=str(tmp_path), resume=False, iterations=1, groups_per_iteration=1,
                   k=2, lr=0.0, sigma=0.1, epochs=3, minibatch=2, kl_limit=1e-9)  # fmt: skip
    pool = InProcessPool(factory)
    t = EGFPOTrainer(cfg, factory, [spec], pool, progress=False)
    pool.broadcast(trainable_state(t.actor), t.version)
    trajs = pool.collect(t.tasks(0)).trajectories
    stats = t.update(trajs)
    # 6 steps in 3 minibatches of 2, 3 epochs, never stopped by a KL limit of 1e-9
    assert stats.gradient_steps == 9 and not stats.early_stop
    assert stats.approx_kl == 0.0 and stats.clip_fraction == 0.0
    # and the log-probs the workers sampled with are the update's, to float precision
    online = [tr for tr in trajs if not tr.expert]
    with torch.no_grad():
        for tr in online:
            mu = t.actor.mean(torch.from_numpy(tr.cond))
            z = (torch.from_numpy(tr.actions) - mu) / cfg.sigma
            again = (-0.5 * z * z - np.log(cfg.sigma) - 0.5 * np.log(2 * np.pi)).sum((1, 2))
            assert np.allclose(again.numpy(), tr.logp_old, rtol=1e-5, atol=1e-3)
