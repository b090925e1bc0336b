"""The OpenVLA-style baseline: training drops the loss, greedy decoding, checkpoints."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from cosfly_policy.interface import Window
from cosfly_policy.models.cosfly_vla.checkpoint import CheckpointError
from cosfly_policy.models.cosfly_vla.processing import (
    collate,
    collate_targets,
    make_targets,
    process_window,
)
from cosfly_policy.policies.openvla_style import (
    OpenVLAStyle,
    OpenVLAStyleConfig,
    OpenVLAStylePolicy,
    load_openvla_checkpoint,
    save_openvla_checkpoint,
)

torch.set_num_threads(1)
SCALES = np.array([5.0, 5.0, 2.0, np.radians(30.0)])


def windows(n: int, seed: int = 0) -> list[Window]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        frames = rng.integers(0, 255, (5, 360, 640, 3), dtype=np.uint8)
        poses = np.column_stack([rng.normal(size=(5, 2)), np.full(5, 12.0), rng.normal(size=5)])
        box = np.array([400.0, 380.0, 420.0, 440.0]) + rng.integers(-50, 50)
        out.append(Window(frames, "Follow the pedestrian in the blue coat.", poses,
                          np.tile(box, (4, 1)), np.ones(4, bool)))  # fmt: skip
    return out


def test_training_drops_the_token_loss():
    torch.manual_seed(0)
    cfg = OpenVLAStyleConfig.tiny()
    model = OpenVLAStyle(cfg)
    ws = windows(4)
    rng = np.random.default_rng(1)
    chunks = [rng.uniform(-0.8, 0.8, (8, 4)) * SCALES for _ in ws]
    inputs = collate([process_window(w, cfg.vla.processing) for w in ws])
    targets = collate_targets(
        [make_targets(c, np.asarray(w.boxes[-1]), True) for c, w in zip(chunks, ws, strict=True)]
    )
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    history = []
    for _ in range(25):
        loss = model(inputs, targets)
        opt.zero_grad()
        loss.total.backward()
        opt.step()
        history.append(loss.as_floats())
    assert history[0]["act"] > 5.0  # ~ln(256): 32 uniform guesses over 256 bins
    assert history[-1]["act"] < 0.5 * history[0]["act"]
    assert history[-1]["total"] < history[0]["total"]


def test_policy_answers_a_finite_chunk_in_wire_units():
    torch.manual_seed(0)
    policy = OpenVLAStylePolicy(OpenVLAStyle(OpenVLAStyleConfig.tiny()))
    pred = policy.predict(windows(1)[0])
    assert pred.chunk.shape == (8, 4) and pred.is_finite()
    assert np.all(np.abs(pred.chunk) <= SCALES + 1e-6)  # bin centres lie inside the range
    assert 0.0 <= pred.visibility <= 1.0 and pred.box.shape == (4,)


def test_checkpoint_round_trip_and_clear_failures(tmp_path):
    torch.manual_seed(0)
    model = OpenVLAStyle(OpenVLAStyleConfig.tiny()).eval()
    path = save_openvla_checkpoint(model, tmp_path / "ovla", metadata={"stage": "test"})
    w = windows(1, seed=5)[0]
    again = load_openvla_checkpoint(path)
    a, b = OpenVLAStylePolicy(model).predict(w), OpenVLAStylePolicy(again).predict(w)
    np.testing.assert_array_equal(a.chunk, b.chunk)

    other = OpenVLAStyleConfig.tiny()
    other.decoder.num_layers = 3
    with pytest.raises(CheckpointError, match=r"decoder\.num_layers: 2 vs 3"):
        load_openvla_checkpoint(path, expected=other)

    weights = path / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_openvla_checkpoint(path)

    doc = json.loads((path / "config.json").read_text())
    doc["format"] = "cosfly-vla"
    (path / "config.json").write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="not a cosfly-openvla-style"):
        load_openvla_checkpoint(path)
