"""RL over an action expert with the direct path (direct_pool > 0) and a residual served at
half: the stored condition carries the decision's direct features, and the actor's
differentiable mean, flown at the residual's gain, is the chunk the serving policy answers
from the flow mean."""

from __future__ import annotations

import numpy as np
import torch
from cosfly_policy.models.cosfly_vla.configuration import CosFlyVLAConfig
from cosfly_policy.models.cosfly_vla.processing import process_window
from cosfly_policy.policies.cosfly_vla_policy import CosFlyVLAPolicy
from cosfly_policy.rl.actor import VLAActor

torch.set_num_threads(1)


def direct_policy() -> CosFlyVLAPolicy:
    config = CosFlyVLAConfig.tiny()
    config.action_expert.direct_pool = 10
    config.processing.prior = "pursuit"  # a residual over the trail, served at half
    policy = CosFlyVLAPolicy(config=config, seed=0, flow_source="mean", flow_steps=1,
                             residual_scale=0.5)  # fmt: skip
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():  # wake the zero-initialised layers, so the direct path matters
        for p in policy.model.action_expert.parameters():
            if not p.any():
                p.copy_(0.3 * torch.randn(p.shape, generator=gen))
    return policy


def test_the_condition_carries_the_direct_features_and_the_mean_is_the_served_chunk(
    grey_window,
):
    policy = direct_policy()
    model = policy.model
    actor = VLAActor(policy, flow_steps=1)
    expert = model.action_expert
    window = grey_window()
    obs = actor.observe(window)
    width = expert.direct[0].in_features
    span = model.encode(model.backbone_inputs(process_window(
        window, model.config.processing, model.config.scales, actor._prior)))[0]["act"][0]  # fmt: skip
    assert obs.cond.shape == (span.numel() + width,)
    torch.testing.assert_close(obs.cond[: span.numel()], span.flatten())

    mu = actor.mean(obs.cond[None])
    inputs = process_window(window, model.config.processing, model.config.scales, actor._prior)
    served = model.sample(inputs, steps=1, x0=model.flow_start(1, "mean")).chunk
    torch.testing.assert_close(mu, served)
    # flown as served (the residual at its gain, over the prior), and back again
    policy.reset()
    np.testing.assert_allclose(actor.to_wire(mu[0].detach()), policy.predict(window).chunk,
                               atol=1e-5)  # fmt: skip
    actor.observe(window)  # the prior's track as at the decision the chunk was flown for
    wire = actor.to_wire(mu[0].detach())
    torch.testing.assert_close(actor.to_model(wire), mu[0].detach(), atol=1e-4, rtol=1e-4)

    # the mean reads the direct features (the span kept, only they swapped for a brighter
    # newest frame's), and the gradients reach the direct path
    bright = actor.observe(grey_window(brighten=60)).cond
    swapped = torch.cat([obs.cond[: span.numel()], bright[span.numel() :]])
    assert not torch.equal(swapped, obs.cond)
    assert (actor.mean(swapped[None]) - mu).abs().max() > 1e-4
    mu.sum().backward()
    assert expert.direct[0].weight.grad is not None and expert.direct[0].weight.grad.any()
