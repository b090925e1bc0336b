"""Egocentric frame, target features and the residual-over-prior chunk (processing.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from cosfly_policy.interface import Window
from cosfly_policy.models.cosfly_vla.configuration import ActionScales, ProcessingConfig
from cosfly_policy.models.cosfly_vla.processing import (
    ActionNormaliser,
    PriorInputs,
    chunk_to_model,
    chunk_to_wire,
    num_state_features,
    state_features,
)

EGO = ProcessingConfig(egocentric=True, target_features=True, prior="pursuit")


def _window(poses):
    return Window(
        frames=np.zeros((5, 360, 640, 3), np.uint8),
        prompt="p",
        poses=np.asarray(poses, float),
        boxes=np.tile(np.array([400, 300, 420, 360], np.float32), (4, 1)),
        visible=np.ones(4, bool),
        stamp=4.0,
    )


def _rotate(poses, angle, about=(0.0, 0.0)):
    c, s = math.cos(angle), math.sin(angle)
    p = np.array(poses, float)
    xy = p[:, :2] - about
    p[:, :2] = np.stack([c * xy[:, 0] - s * xy[:, 1], s * xy[:, 0] + c * xy[:, 1]], 1) + about
    p[:, 3] += angle
    return p


def test_residual_and_heading_frame_round_trip():
    rng = np.random.default_rng(0)
    chunk = rng.normal(0, 1, (8, 4)).astype(np.float32)
    prior = PriorInputs(rng.normal(0, 1, (8, 4)), np.zeros(2), np.zeros(2), 0.0, True)
    pose = np.array([3.0, -2.0, 12.0, 2.1])
    norm = ActionNormaliser()
    model = chunk_to_model(chunk, pose, EGO, prior, norm)
    back = chunk_to_wire(model, pose, EGO, prior, norm)
    np.testing.assert_allclose(back, chunk, atol=1e-5)
    # A chunk equal to the prior is a zero residual; straight ahead is +x in the heading frame.
    assert float(chunk_to_model(prior.chunk, pose, EGO, prior, norm).abs().max()) < 1e-6
    ahead = np.zeros((8, 4))
    ahead[:, :2] = [math.cos(2.1), math.sin(2.1)]
    ego = chunk_to_model(ahead, pose, ProcessingConfig(egocentric=True), None, norm).numpy()
    np.testing.assert_allclose(ego[:, :2], np.tile([1 / 5, 0], (8, 1)), atol=1e-6)


def test_egocentric_state_rows_do_not_change_when_the_world_turns():
    rng = np.random.default_rng(1)
    poses = np.column_stack([rng.normal(0, 3, (5, 2)), np.full(5, 12.0), rng.uniform(-3, 3, 5)])
    prior = PriorInputs(np.zeros((8, 4)), np.array([20.0, 5.0]), np.array([1.0, 0.3]), 1.5, True)
    angle = 1.1
    turned = _rotate(poses, angle)
    c, s = math.cos(angle), math.sin(angle)
    turned_prior = PriorInputs(
        np.zeros((8, 4)),
        np.array([c * 20.0 - s * 5.0, s * 20.0 + c * 5.0]),
        np.array([c * 1.0 - s * 0.3, s * 1.0 + c * 0.3]),
        1.5,
        True,
    )
    a = state_features(_window(poses), ActionScales(), EGO, prior)
    b = state_features(_window(turned), ActionScales(), EGO, turned_prior)
    assert a.shape == (5, num_state_features(EGO))
    np.testing.assert_allclose(a, b, atol=1e-5)
    # In the map frame the same turn changes the rows: that is what egocentric removes.
    map_cfg = ProcessingConfig(target_features=True)
    assert not np.allclose(
        state_features(_window(poses), ActionScales(), map_cfg, prior),
        state_features(_window(turned), ActionScales(), map_cfg, turned_prior),
        atol=1e-3,
    )
    # Target features sit on the current row only.
    n = num_state_features(ProcessingConfig())
    assert np.all(a[:-1, n:] == 0) and a[-1, -1] == 1.0


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    """A v1 checkpoint carried over to the prior layout, and a live first window."""
    from cosfly_policy.models.cosfly_vla.checkpoint import save_checkpoint
    from cosfly_policy.training.dagger import DaggerConfig, init_model
    from cosfly_sim.env import TrackingEnv
    from cosfly_sim.suites import load_suite

    path = tmp_path_factory.mktemp("ckpt") / "converted"
    save_checkpoint(init_model("", DaggerConfig()), path)
    spec = load_suite("seen-test").episodes[0]
    env = TrackingEnv(render=True)
    try:
        frames = env.reset(spec)
    finally:
        env.close()
    window = Window(
        frames=np.stack([f.image for f in frames]),
        prompt=spec.prompt,
        poses=np.stack([f.uav_pose for f in frames]),
        boxes=np.stack([f.truth.bbox for f in frames[:-1]]).astype(np.float32),
        visible=np.array([f.truth.visible for f in frames[:-1]]),
        stamp=frames[-1].stamp,
    )
    return path, window


def test_a_converted_v1_checkpoint_starts_as_its_prior(converted):
    from cosfly_policy.policies.cosfly_vla_policy import CosFlyVLAPolicy
    from cosfly_policy.policies.pursuit import PursuitPolicy

    path, window = converted
    policy = CosFlyVLAPolicy(checkpoint=path, flow_source="mean")
    mine, theirs = policy.predict(window), PursuitPolicy().predict(window)
    assert np.abs(theirs.chunk).max() > 0.5  # the prior does move
    np.testing.assert_allclose(mine.chunk, theirs.chunk, atol=1e-4)
    assert policy.config.processing.egocentric and policy.config.processing.prior == "pursuit"


def test_the_prior_geometry_comes_from_the_checkpoint_metadata(converted, tmp_path):
    """A checkpoint flies the prior it was exported with; the keyword overrides it."""
    import json
    import shutil

    from cosfly_policy.policies.cosfly_vla_policy import CosFlyVLAPolicy
    from cosfly_policy.policies.pursuit import PursuitConfig, PursuitPolicy

    path, window = converted
    far = tmp_path / "far"
    shutil.copytree(path, far)
    doc = json.loads((far / "config.json").read_text())
    doc["metadata"]["prior_config"] = {"standoff_m": 28.0, "view_elevation": 0.436}
    (far / "config.json").write_text(json.dumps(doc))
    v3_prior = PursuitConfig(standoff_m=28.0, view_elevation=0.436)
    mine = CosFlyVLAPolicy(checkpoint=far, flow_source="mean").predict(window)
    theirs = PursuitPolicy(v3_prior).predict(window)
    np.testing.assert_allclose(mine.chunk, theirs.chunk, atol=1e-4)
    near = CosFlyVLAPolicy(checkpoint=far, flow_source="mean", prior_config=PursuitConfig())
    assert np.abs(near.predict(window).chunk[:, 2] - mine.chunk[:, 2]).max() > 0.1  # altitude


def test_the_rl_actor_converts_actions_around_the_observed_prior(converted):
    import torch
    from cosfly_policy.policies.cosfly_vla_policy import CosFlyVLAPolicy
    from cosfly_policy.policies.pursuit import PursuitPolicy
    from cosfly_policy.rl.actor import VLAActor

    path, window = converted
    actor = VLAActor(CosFlyVLAPolicy(checkpoint=path, flow_source="mean"))
    seen = actor.observe(window)
    prior = PursuitPolicy().predict(window).chunk
    # The flow mean is the zero residual: the actor serves the prior, as the policy does.
    mean = actor.mean(seen.cond.unsqueeze(0))[0]
    np.testing.assert_allclose(actor.to_wire(mean), prior, atol=1e-4)
    chunk = prior + np.random.default_rng(0).normal(0, 0.5, prior.shape).astype(np.float32)
    np.testing.assert_allclose(actor.to_wire(actor.to_model(chunk)), chunk, atol=1e-4)
    assert torch.allclose(actor.to_model(prior), torch.zeros(8, 4), atol=1e-5)


def test_residual_scale_zero_flies_the_prior_and_one_does_not(converted, tmp_path):
    import torch
    from cosfly_policy.models.cosfly_vla.checkpoint import load_checkpoint, save_checkpoint
    from cosfly_policy.policies.cosfly_vla_policy import CosFlyVLAPolicy
    from cosfly_policy.policies.pursuit import PursuitPolicy

    path, window = converted
    model = load_checkpoint(path)
    with torch.no_grad():  # a residual that is far from zero
        model.action_expert.out.bias.copy_(torch.tensor([0.5, -0.5, 0.2, 0.3]))
    save_checkpoint(model, tmp_path / "moved", {"residual_scale": 0.0})
    prior = PursuitPolicy().predict(window).chunk
    served = CosFlyVLAPolicy(checkpoint=tmp_path / "moved", flow_source="mean")
    assert served.residual_scale == 0.0  # read from the checkpoint's metadata
    np.testing.assert_allclose(served.predict(window).chunk, prior, atol=1e-5)
    full = CosFlyVLAPolicy(checkpoint=tmp_path / "moved", flow_source="mean", residual_scale=1)
    assert np.abs(full.predict(window).chunk - prior).max() > 0.5


def test_residual_axes_serve_the_sideways_move_alone(converted, tmp_path):
    import torch
    from cosfly_policy.models.cosfly_vla.checkpoint import load_checkpoint, save_checkpoint
    from cosfly_policy.models.cosfly_vla.processing import rotate_xy
    from cosfly_policy.policies.cosfly_vla_policy import CosFlyVLAPolicy
    from cosfly_policy.policies.pursuit import PursuitPolicy

    path, window = converted
    model = load_checkpoint(path)
    with torch.no_grad():  # the same residual on every axis
        model.action_expert.out.bias.copy_(torch.tensor([0.5, -0.5, 0.2, 0.3]))
    save_checkpoint(model, tmp_path / "moved", {"residual_scale": 1.0})
    prior = PursuitPolicy().predict(window).chunk
    sideways = CosFlyVLAPolicy(checkpoint=tmp_path / "moved", flow_source="mean",
                               residual_axes=[0, 1, 0, 0]).predict(window).chunk  # fmt: skip
    moved = sideways - prior
    ego = rotate_xy(moved[:, :2], -float(window.poses[-1][3]))  # (forward, left)
    np.testing.assert_allclose(ego[:, 0], 0.0, atol=1e-4)
    np.testing.assert_allclose(moved[:, 2:], 0.0, atol=1e-5)
    assert np.abs(ego[:, 1]).max() > 0.5
    with pytest.raises(ValueError, match="4 finite factors"):
        CosFlyVLAPolicy(checkpoint=tmp_path / "moved", residual_axes=[1, 1, float("nan"), 1])


def test_confidence_gain_keeps_an_agreed_answer_and_drops_a_disputed_one():
    import torch
    from cosfly_policy.policies.cosfly_vla_policy import confidence_gain

    answer = torch.full((8, 4), 0.4)
    agreed = answer.expand(6, 8, 4) + 1e-4 * torch.randn(6, 8, 4)
    disputed = torch.cat([answer.expand(3, 8, 4), -answer.expand(3, 8, 4)])
    np.testing.assert_allclose(confidence_gain(answer, agreed, 1.0).numpy(), 1.0, atol=1e-4)
    assert float(confidence_gain(answer, disputed, 1.0).max()) < 0.5
    np.testing.assert_allclose(confidence_gain(answer, disputed, 0.0).numpy(), 1.0)
    still = torch.zeros(8, 4)  # no answer and no spread: nothing to shrink
    np.testing.assert_allclose(confidence_gain(still, still.expand(4, 8, 4), 1.0).numpy(), 1.0)


def test_draws_share_the_condition_as_separate_samples_would(converted):
    import torch
    from cosfly_policy.models.cosfly_vla.checkpoint import load_checkpoint

    path, _ = converted
    expert = load_checkpoint(path).action_expert
    gen = torch.Generator().manual_seed(0)
    z_act = torch.randn(2, 16, expert.memory_proj.in_features, generator=gen)
    direct = None
    if expert.direct is not None:
        direct = torch.randn(2, expert.direct[0].in_features, generator=gen)
    draws = expert.sample_many(
        z_act, 3, 4, generator=torch.Generator().manual_seed(1), direct=direct
    )
    x0 = torch.randn((6, expert.cfg.horizon, expert.cfg.action_dim),
                     generator=torch.Generator().manual_seed(1))  # fmt: skip
    for b in range(2):
        for k in range(3):
            one = expert.sample(z_act[b : b + 1], 4, x0=x0[b * 3 + k : b * 3 + k + 1],
                                direct=None if direct is None else direct[b : b + 1])  # fmt: skip
            torch.testing.assert_close(draws[b, k], one[0], atol=1e-5, rtol=1e-4)


def test_the_gate_pulls_the_residual_towards_the_prior_axis_by_axis(converted, tmp_path):
    import torch
    from cosfly_policy.models.cosfly_vla.checkpoint import load_checkpoint, save_checkpoint
    from cosfly_policy.policies.cosfly_vla_policy import CosFlyVLAPolicy
    from cosfly_policy.policies.pursuit import PursuitPolicy

    path, window = converted
    model = load_checkpoint(path)
    with torch.no_grad():  # a residual away from zero whose draws spread with the noise
        out = model.action_expert.out
        out.weight.copy_(
            0.3 * torch.randn(out.weight.shape, generator=torch.Generator().manual_seed(0))
        )
        out.bias.copy_(torch.tensor([0.5, -0.5, 0.2, 0.3]))
    path = tmp_path / "spread"
    save_checkpoint(model, path)
    prior = PursuitPolicy().predict(window).chunk
    plain = CosFlyVLAPolicy(checkpoint=path, flow_source="mean", residual_scale=1.0)
    gated = CosFlyVLAPolicy(checkpoint=path, flow_source="mean", residual_scale=1.0,
                            confidence_gate=4.0, gate_draws=6)  # fmt: skip
    free, held = plain.predict(window), gated.predict(window)
    gain = held.extra["gate"]
    assert gain.shape == (4,) and np.all((gain >= 0) & (gain <= 1)) and gain.min() < 0.99
    # the gain only shrinks: per waypoint the horizontal move (a rotation of the heading
    # frame's), the vertical one and the yaw are no larger than ungated
    moved, free_moved = held.chunk - prior, free.chunk - prior
    horizontal = np.linalg.norm(moved[:, :2], axis=1)
    assert np.all(horizontal <= np.linalg.norm(free_moved[:, :2], axis=1) + 1e-4)
    assert np.all(np.abs(moved[:, 2:]) <= np.abs(free_moved[:, 2:]) + 1e-4)
    assert np.abs(moved - free_moved).max() > 1e-3
    off = CosFlyVLAPolicy(checkpoint=path, flow_source="mean", residual_scale=1.0,
                          confidence_gate=0.0)  # fmt: skip
    np.testing.assert_allclose(off.predict(window).chunk, free.chunk, atol=1e-6)
    with pytest.raises(ValueError, match="confidence_gate"):
        CosFlyVLAPolicy(checkpoint=path, confidence_gate=-1.0)
