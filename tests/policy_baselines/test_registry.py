"""make_policy: every policy id, shipped-default and random checkpoints."""

from __future__ import annotations

import logging

import cosfly_policy.policies as registry
import numpy as np
import pytest
import torch
from cosfly_policy.interface import Policy, Window
from cosfly_policy.models.cosfly_vla import CosFlyVLAConfig
from cosfly_policy.models.cosfly_vla.checkpoint import CheckpointError
from cosfly_policy.policies import MissingCheckpointError, make_policy
from cosfly_policy.policies.openvla_style import OpenVLAStyleConfig

torch.set_num_threads(1)


def a_window(privileged=None) -> Window:
    frames = np.zeros((5, 360, 640, 3), np.uint8)
    poses = np.column_stack([np.zeros((5, 2)), np.full(5, 12.0), np.zeros(5)])
    boxes = np.tile([480.0, 400.0, 500.0, 460.0], (4, 1))
    return Window(frames, "Follow the pedestrian.", poses, boxes, np.ones(4, bool),
                  privileged=privileged)  # fmt: skip


@pytest.fixture
def nothing_shipped(tmp_path, monkeypatch):
    monkeypatch.setattr(registry, "default_checkpoint", lambda name: tmp_path / name)


def test_servo_and_expert():
    servo = make_policy("servo")
    assert isinstance(servo, Policy) and servo.name == "servo"
    assert servo.predict(a_window()).chunk.shape == (8, 4)
    expert = make_policy("expert")
    assert expert.name == "expert"
    chunk = np.full((8, 4), 0.25, np.float32)
    np.testing.assert_array_equal(expert.predict(a_window({"expert_chunk": chunk})).chunk, chunk)


def test_missing_default_checkpoint_fails_clearly_or_falls_back(nothing_shipped, caplog):
    with caplog.at_level(logging.ERROR), pytest.raises(MissingCheckpointError, match="no trained"):
        make_policy("cosfly-vla")
    assert "no trained checkpoint is shipped" in caplog.text
    with pytest.raises(MissingCheckpointError):
        make_policy("openvla-style")
    with caplog.at_level(logging.WARNING):
        policy = make_policy("cosfly-vla", fallback="random", config=CosFlyVLAConfig.tiny())
    assert "falling back to an untrained" in caplog.text
    assert policy.name == "cosfly-vla" and policy.predict(a_window()).is_finite()


def test_random_checkpoint_is_seeded():
    cfg = OpenVLAStyleConfig.tiny()
    a = make_policy("openvla-style", checkpoint="random", config=cfg, seed=3)
    b = make_policy("openvla-style", checkpoint="random", config=cfg, seed=3)
    assert a.name == "openvla-style"
    np.testing.assert_array_equal(a.predict(a_window()).chunk, b.predict(a_window()).chunk)
    vla = make_policy("cosfly-vla", checkpoint="random", config=CosFlyVLAConfig.tiny())
    assert vla.predict(a_window()).chunk.shape == (8, 4)


def test_bad_names_and_paths(tmp_path):
    with pytest.raises(ValueError, match="unknown policy"):
        make_policy("pi0")
    with pytest.raises(CheckpointError):
        make_policy("cosfly-vla", checkpoint=tmp_path / "absent")
    with pytest.raises(ValueError, match="fallback"):
        make_policy("cosfly-vla", fallback="maybe")


@pytest.mark.parametrize("name", ["cosfly-vla", "openvla-style"])
def test_the_shipped_checkpoints_load_by_default_and_answer(name):
    path = registry.default_checkpoint(name)
    assert (path / "model.safetensors").stat().st_size < 20 * 2**20  # the repository limit
    policy = make_policy(name)  # no checkpoint argument: the shipped one
    first, second = policy.predict(a_window()), policy.predict(a_window())
    assert first.is_finite() and first.chunk.shape == (8, 4)
    if name == "cosfly-vla":  # trained weights, not a fresh init: differs from random
        random = make_policy(name, checkpoint="random").predict(a_window())
        assert not np.allclose(first.box, random.box)
    else:  # greedy token decoding is deterministic
        np.testing.assert_array_equal(first.chunk, second.chunk)
