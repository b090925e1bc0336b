"""Checkpoints: exact round trip, mismatched configs and damaged files fail clearly."""

from __future__ import annotations

import json

import pytest
import torch
from cosfly_policy.models.cosfly_vla import CosFlyVLA, CosFlyVLAConfig
from cosfly_policy.models.cosfly_vla.checkpoint import (
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
)
from cosfly_policy.policies.cosfly_vla_policy import CosFlyVLAPolicy
from vla_helpers import synthetic_window


@pytest.fixture
def saved(tmp_path):
    torch.manual_seed(0)
    model = CosFlyVLA(CosFlyVLAConfig.tiny())
    save_checkpoint(model, tmp_path / "ckpt", metadata={"stage": "test"})
    return model, tmp_path / "ckpt"


def test_round_trip_is_exact(saved):
    model, path = saved
    loaded = load_checkpoint(path, expected=CosFlyVLAConfig.tiny())
    a, b = model.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert loaded.normaliser == model.normaliser
    # same weights -> the policy built on the checkpoint answers like the original model
    window, _ = synthetic_window(0)
    original = CosFlyVLAPolicy(config=CosFlyVLAConfig.tiny(), seed=3)
    original.model = model.eval()  # the in-memory model that was saved
    p1 = CosFlyVLAPolicy(checkpoint=path, seed=3)
    p2 = CosFlyVLAPolicy(checkpoint=path / "model.safetensors", seed=3)
    r0, r1, r2 = original.predict(window), p1.predict(window), p2.predict(window)
    assert (r0.chunk == r1.chunk).all() and (r0.box == r1.box).all()
    assert (r1.chunk == r2.chunk).all() and (r1.box == r2.box).all()


def test_mismatched_config_names_the_field(saved):
    _, path = saved
    other = CosFlyVLAConfig.tiny()
    other.action_expert.depth = 5
    other.queries.num_box = 8
    with pytest.raises(CheckpointError) as err:
        load_checkpoint(path, expected=other)
    assert "action_expert.depth: 2 vs 5" in str(err.value)
    assert "queries.num_box: 16 vs 8" in str(err.value)


def test_truncated_weights_and_config_give_clear_errors(saved):
    _, path = saved
    weights = path / "model.safetensors"
    data = weights.read_bytes()
    weights.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt safetensors"):
        load_checkpoint(path)
    config = path / "config.json"
    config.write_text(config.read_text()[:40])
    with pytest.raises(CheckpointError, match="truncated or corrupt JSON"):
        load_checkpoint(path)


def test_wrong_version_and_edited_weights_are_refused(saved):
    model, path = saved
    doc = json.loads((path / "config.json").read_text())
    doc["config"]["action_expert"]["hidden_size"] = 32  # config no longer fits the weights
    (path / "config.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="shapes differ"):
        load_checkpoint(path)
    doc["format_version"] = 99
    (path / "config.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="format version 99"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="no such directory"):
        load_checkpoint(path / "nope")
