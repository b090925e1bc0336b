"""The action expert's direct path: the pooled newest frame and the state rows around the
backbone (ActionExpertConfig.direct_pool)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from cosfly_policy.models.cosfly_vla.action_expert import direct_features
from cosfly_policy.models.cosfly_vla.configuration import CosFlyVLAConfig
from cosfly_policy.models.cosfly_vla.modeling import CosFlyVLA
from cosfly_policy.models.cosfly_vla.processing import process_window
from cosfly_policy.training.dagger import carry_over
from vla_helpers import synthetic_window, wake_zero_inits


def test_direct_features_match_a_numpy_pooling_of_the_cached_uint8_frame():
    """The same features bench/residual_probe.py reads off a cache's uint8 arrays."""
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (3, 5, 3, 90, 160), dtype=np.uint8)
    state = rng.normal(size=(3, 5, 7)).astype(np.float32)
    got = direct_features(torch.from_numpy(frames).float() / 255.0, torch.from_numpy(state), 10)
    grey = frames[:, -1].astype(np.float64).mean(axis=1) / 255.0
    pooled = grey.reshape(3, 9, 10, 16, 10).mean(axis=(2, 4)).reshape(3, -1)
    want = np.concatenate([2.0 * pooled - 1.0, state.reshape(3, -1)], axis=1)
    assert got.shape == (3, 144 + 35)
    np.testing.assert_allclose(got.numpy(), want, atol=1e-5)


def _inputs(model: CosFlyVLA, seed: int, brighten: int = 0):
    window, _ = synthetic_window(seed)
    frames = window.frames.copy()
    frames[-1] = np.clip(frames[-1].astype(int) + brighten, 0, 255).astype(np.uint8)
    window.frames = frames
    return process_window(window, model.config.processing, model.config.scales)


def _mean_chunk(model: CosFlyVLA, inputs) -> torch.Tensor:
    return model.sample(inputs, steps=1, x0=model.flow_start(1, "mean")).chunk


def test_a_model_carried_over_to_the_direct_path_answers_as_before_until_it_is_trained():
    torch.manual_seed(0)
    old = CosFlyVLA(CosFlyVLAConfig.tiny()).eval()
    wake_zero_inits(old)
    config = CosFlyVLAConfig.from_dict(old.config.to_dict())
    config.action_expert.direct_pool = 10
    new = carry_over(old, config).eval()
    assert new.action_expert.direct is not None and old.action_expert.direct is None
    inputs = _inputs(old, seed=1)
    torch.testing.assert_close(_mean_chunk(new, inputs), _mean_chunk(old, inputs))

    # once its last layer is awake, the answer follows the newest frame through the path
    wake_zero_inits(new, seed=2, std=0.5)  # only the path's last layer is still zero
    brighter = _inputs(new, seed=1, brighten=60)
    moved = (_mean_chunk(new, brighter) - _mean_chunk(new, inputs)).abs().max()
    with torch.no_grad():
        new.action_expert.direct[2].weight.zero_()
        new.action_expert.direct[2].bias.zero_()
    still = (_mean_chunk(new, brighter) - _mean_chunk(new, inputs)).abs().max()
    assert float(moved) > 5 * float(still)  # still: what the backbone alone reads


def test_an_expert_with_the_path_refuses_to_answer_without_its_features():
    config = CosFlyVLAConfig.tiny()
    config.action_expert.direct_pool = 10
    model = CosFlyVLA(config).eval()
    z = torch.zeros(1, config.queries.num_act, config.connector.out_size)
    with pytest.raises(ValueError, match="direct features"):
        model.action_expert.sample(z, steps=1)


def test_scene_inputs_widen_the_path_and_carry_over_starts_them_at_zero():
    from cosfly_policy.models.cosfly_vla.processing import SCENE_FEATURES, PriorInputs

    torch.manual_seed(0)
    config = CosFlyVLAConfig.tiny()
    config.action_expert.direct_pool = 10
    old = CosFlyVLA(config).eval()
    wake_zero_inits(old, seed=3, std=0.5)
    with_scene = CosFlyVLAConfig.from_dict(config.to_dict())
    with_scene.processing.scene_inputs = True
    new = carry_over(old, with_scene).eval()
    width = old.action_expert.direct[0].in_features
    assert new.action_expert.direct[0].in_features == width + len(SCENE_FEATURES)

    window, _ = synthetic_window(1)
    seen = PriorInputs(np.zeros((8, 4)), np.array([12.0, 1.0]), np.array([1.2, 0.0]), 0.0, True)
    inputs = process_window(window, new.config.processing, new.config.scales, seen)
    assert inputs.scene.shape == (1, len(SCENE_FEATURES))
    plain = process_window(window, old.config.processing, old.config.scales, seen)
    assert plain.scene is None
    # The new columns start at zero: the carried-over expert answers as the old one did.
    torch.testing.assert_close(_mean_chunk(new, inputs), _mean_chunk(old, plain))
    # ... and follows the reading once they are trained.
    with torch.no_grad():
        new.action_expert.direct[0].weight[:, width:].normal_(0.0, 1.0)
    moved = inputs.to("cpu")
    moved.scene = inputs.scene + 1.0
    assert (_mean_chunk(new, moved) - _mean_chunk(new, inputs)).abs().max() > 1e-4
    with pytest.raises(ValueError, match="scene inputs"):
        _mean_chunk(new, plain)
