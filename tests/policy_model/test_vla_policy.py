"""CosFlyVLAPolicy behind interface.Policy."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from cosfly_policy.interface import Policy
from cosfly_policy.models.cosfly_vla import CosFlyVLAConfig
from cosfly_policy.policies.cosfly_vla_policy import CosFlyVLAPolicy
from vla_helpers import synthetic_window


def test_default_policy_answers_a_window_with_finite_shapes():
    policy = CosFlyVLAPolicy(seed=0)
    assert isinstance(policy, Policy) and policy.name == "cosfly-vla"
    pred = policy.predict(synthetic_window(0)[0])
    assert pred.chunk.shape == (8, 4) and pred.box.shape == (4,)
    assert pred.is_finite() and 0.0 <= pred.visibility <= 1.0
    assert np.all((pred.box >= 0) & (pred.box <= 1000)) and pred.box[0] <= pred.box[2]
    assert "think" not in pred.extra


def test_same_seed_same_answers_and_reset_replays():
    window = synthetic_window(1)[0]
    a, b = (
        CosFlyVLAPolicy(config=CosFlyVLAConfig.tiny(), seed=4),
        CosFlyVLAPolicy(config=CosFlyVLAConfig.tiny(), seed=4),
    )
    first = [a.predict(window).chunk for _ in range(2)]
    assert not np.array_equal(first[0], first[1])  # fresh flow noise per decision
    assert np.array_equal(first[0], b.predict(window).chunk)
    a.reset()
    assert np.array_equal(a.predict(window).chunk, first[0])
    other = CosFlyVLAPolicy(config=CosFlyVLAConfig.tiny(), seed=5)
    assert not np.array_equal(other.predict(window).box, a.predict(window).box)


def test_think_block_path_generates_and_answers():
    policy = CosFlyVLAPolicy(config=CosFlyVLAConfig.tiny(), seed=2, think=True, max_think_tokens=5)
    pred = policy.predict(synthetic_window(2)[0])
    assert isinstance(pred.extra["think"], str) and pred.extra["think"]
    assert pred.chunk.shape == (8, 4) and pred.is_finite()
    plain = CosFlyVLAPolicy(config=CosFlyVLAConfig.tiny(), seed=2).predict(synthetic_window(2)[0])
    assert not np.allclose(plain.box, pred.box)  # the spans read the generated trace


def test_non_finite_model_output_becomes_a_hold():
    policy = CosFlyVLAPolicy(config=CosFlyVLAConfig.tiny(), seed=0)
    with torch.no_grad():
        policy.model.box_head.mlp[-1].bias.fill_(float("nan"))
    pred = policy.predict(synthetic_window(3)[0])
    assert pred.extra.get("hold") and pred.visibility == 0.0 and not pred.chunk.any()


def test_bad_window_raises_for_the_caller_to_hold():
    window = synthetic_window(4)[0]
    window.poses[0, 3] = np.inf
    with pytest.raises(ValueError, match="poses"):
        CosFlyVLAPolicy(config=CosFlyVLAConfig.tiny()).predict(window)


def test_flow_mean_serving_is_the_euler_integral_from_zero():
    from cosfly_policy.models.cosfly_vla.processing import process_window

    window = synthetic_window(5)[0]
    policy = CosFlyVLAPolicy(config=CosFlyVLAConfig.tiny(), seed=4, flow_source="mean")
    first, second = policy.predict(window).chunk, policy.predict(window).chunk
    assert np.array_equal(first, second)  # no noise: every call gives the flow mean
    # The mean is the Euler integral from x0 = 0, whatever the generator holds.
    model = policy.model
    inputs = process_window(window, model.config.processing, model.config.scales)
    cfg = model.config.action_expert
    zero = torch.zeros((1, cfg.horizon, cfg.action_dim))
    with torch.no_grad():
        expected = model.sample(inputs, steps=policy.flow_steps, x0=zero).chunk[0]
    np.testing.assert_allclose(first, model.normaliser.to_wire(expected), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="flow_source"):
        CosFlyVLAPolicy(config=CosFlyVLAConfig.tiny(), flow_source="zero")
    assert model.flow_start(3, "noise") is None  # sample() draws it per decision
    assert torch.equal(model.flow_start(3, "mean"), zero.expand(3, -1, -1))
    with pytest.raises(ValueError, match="flow source"):
        model.flow_start(1, "zero")


def test_flow_steps_come_from_the_checkpoint_unless_asked(tmp_path):
    from cosfly_policy.models.cosfly_vla.checkpoint import save_checkpoint
    from cosfly_policy.models.cosfly_vla.processing import process_window

    policy = CosFlyVLAPolicy(config=CosFlyVLAConfig.tiny(), seed=4, flow_source="mean")
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():  # a fresh expert answers zero (adaLN-Zero); give it a flow to follow
        for param in policy.model.action_expert.parameters():
            param.add_(0.2 * torch.randn(param.shape, generator=gen))
    save_checkpoint(policy.model, tmp_path / "one", {"flow_source": "mean", "flow_steps": 1})
    served = CosFlyVLAPolicy(checkpoint=tmp_path / "one")
    assert served.flow_steps == 1 and policy.flow_steps == policy.config.action_expert.flow_steps
    assert CosFlyVLAPolicy(checkpoint=tmp_path / "one", flow_steps=4).flow_steps == 4
    # One step from x0 = 0 flies the velocity at (0, t = 0), and differs from eight.
    window = synthetic_window(6)[0]
    model = served.model
    inputs = process_window(window, model.config.processing, model.config.scales)
    cfg = model.config.action_expert
    zero = torch.zeros((1, cfg.horizon, cfg.action_dim))
    with torch.no_grad():
        z, _ = model.encode(model.backbone_inputs(inputs))
        velocity = model.action_expert(zero, torch.zeros(1), z["act"])[0]
    np.testing.assert_allclose(served.predict(window).chunk, model.normaliser.to_wire(velocity),
                               rtol=1e-5, atol=1e-6)  # fmt: skip
    assert not np.allclose(served.predict(window).chunk, policy.predict(window).chunk)
    with pytest.raises(ValueError, match="flow_steps"):
        CosFlyVLAPolicy(config=CosFlyVLAConfig.tiny(), flow_steps=0)
