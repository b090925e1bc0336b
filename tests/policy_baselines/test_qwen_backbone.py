"""The Qwen3.5 backbone path on a tiny random Qwen3.5 built here (no downloaded weights):
local-only loading, special tokens, LoRA placement on the hybrid decoder, forward and
backward through CosFlyVLA."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from cosfly_policy.interface import Window
from cosfly_policy.models.cosfly_vla import CosFlyVLA, CosFlyVLAConfig
from cosfly_policy.models.cosfly_vla.backbone import SPECIAL_TOKENS
from cosfly_policy.models.cosfly_vla.checkpoint import load_checkpoint, save_checkpoint
from cosfly_policy.models.cosfly_vla.pick import span_indices
from cosfly_policy.models.cosfly_vla.processing import (
    collate,
    collate_targets,
    make_targets,
    process_window,
)
from cosfly_policy.models.cosfly_vla.qwen_backbone import QwenBackbone, load_local_qwen
from cosfly_policy.models.cosfly_vla.qwen_tiny import TinyQwenSpec, write_tiny_qwen

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def qwen_dir(tmp_path_factory):
    # 8 decoder layers, full attention every 4th: layers 3 and 7 are full, the rest linear.
    return write_tiny_qwen(tmp_path_factory.mktemp("tiny_qwen"), TinyQwenSpec(num_layers=8))


def qwen_config(path, targets=("q_proj", "k_proj", "v_proj", "o_proj")) -> CosFlyVLAConfig:
    cfg = CosFlyVLAConfig.tiny()
    cfg.backbone.kind = "qwen3_5"
    cfg.backbone.qwen.model_path = str(path)
    cfg.backbone.qwen.lora_targets = tuple(targets)
    return cfg


def window(seed: int) -> Window:
    rng = np.random.default_rng(seed)
    return Window(
        frames=rng.integers(0, 255, (5, 360, 640, 3), dtype=np.uint8),
        prompt="Follow the pedestrian in the red jacket.",
        poses=np.column_stack([np.arange(5.0), np.zeros(5), np.full(5, 12.0), np.zeros(5)]),
        boxes=np.tile([480.0, 400.0, 500.0, 460.0], (4, 1)),
        visible=np.array([True, True, False, True]),
    )


def test_loader_is_local_only_and_names_the_problem(tmp_path, qwen_dir):
    with pytest.raises(FileNotFoundError, match="not a local model directory"):
        load_local_qwen(str(tmp_path / "nowhere"))
    with pytest.raises(FileNotFoundError, match="model_path"):
        load_local_qwen("")
    # A hub-style id is not a directory: refused before transformers could fetch it.
    with pytest.raises(FileNotFoundError):
        load_local_qwen("Qwen/Qwen3.5-0.8B")
    with pytest.raises(ValueError, match="torch_dtype"):
        load_local_qwen(str(qwen_dir), dtype="float8")


def test_lora_lands_on_full_attention_qkvo_only(qwen_dir):
    torch.manual_seed(0)
    bb = QwenBackbone(qwen_config(qwen_dir))
    full = [i for i, t in enumerate(bb.layer_types) if t == "full_attention"]
    assert full == [3, 7] and len(bb.layer_types) == 8
    expected = sorted(
        f"model.language_model.layers.{i}.self_attn.{p}"
        for i in full for p in ("q_proj", "k_proj", "v_proj", "o_proj")
    )  # fmt: skip
    assert bb.lora_module_names() == expected
    trainable = [n for n, p in bb.named_parameters() if p.requires_grad]
    assert {"query_embed", "added_embed"} <= set(trainable)
    assert all("lora_" in n or n in ("query_embed", "added_embed") for n in trainable)
    assert sum("lora_" in n for n in trainable) == 2 * len(expected)  # A and B per module
    assert all("linear_attn" not in n and "visual" not in n for n in trainable)
    # Every CosFly special token is one token id of the tokenizer.
    for tok in SPECIAL_TOKENS:
        assert len(bb.tokenizer(tok, add_special_tokens=False)["input_ids"]) == 1


def test_lora_targets_are_configurable(qwen_dir):
    bb = QwenBackbone(qwen_config(qwen_dir, targets=("in_proj_qkv", "out_proj")))
    names = bb.lora_module_names()
    linear = [i for i, t in enumerate(bb.layer_types) if t == "linear_attention"]
    assert names == sorted(
        f"model.language_model.layers.{i}.linear_attn.{p}"
        for i in linear for p in ("in_proj_qkv", "out_proj")
    )  # fmt: skip


def test_forward_backward_through_cosfly_vla(qwen_dir):
    torch.manual_seed(0)
    model = CosFlyVLA(qwen_config(qwen_dir))
    inputs = collate([process_window(window(s), model.config.processing) for s in (0, 1)])
    targets = collate_targets([
        make_targets(np.full((8, 4), 0.3), np.array([480, 400, 500, 460.0]), True,
                     think="the target walked behind the tree"),
        make_targets(np.full((8, 4), -0.2), np.array([480, 400, 500, 460.0]), False),
    ])  # fmt: skip

    # The sequence contract: spans found by Pick from the boundary ids, think tokens only
    # on the sample that has a trace.
    binputs = model.backbone_inputs(inputs, targets.think)
    out = model.backbone(binputs)
    for kind, (boi, eoi) in out.boundary_ids.items():
        assert torch.equal(span_indices(out.input_ids, boi, eoi), out.span_positions[kind])
    assert out.span_positions["act"].shape == (2, 16) and out.span_positions["vis"].shape == (2, 1)
    assert out.think_mask[0].any() and not out.think_mask[1].any()
    trace = model.backbone.decode(out.input_ids[0][out.think_mask[0]].tolist())
    assert trace == "the target walked behind the tree</think>"

    loss = model(inputs, targets, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(loss.total) and loss.lm > 0
    loss.total.backward()
    backbone_grads = {
        n for n, p in model.backbone.named_parameters() if p.grad is not None and p.grad.any()
    }
    assert backbone_grads, "no gradient reached the backbone"
    assert all("lora_" in n or n in ("query_embed", "added_embed") for n in backbone_grads)
    assert any("lora_B" in n for n in backbone_grads)  # lora_A gets one once B is non-zero
    assert "query_embed" in backbone_grads
    frozen = [n for n, p in model.named_parameters() if not p.requires_grad]
    assert frozen and all(model.get_parameter(n).grad is None for n in frozen)
    assert model.box_head.mlp[0].weight.grad.any() and model.vis_head.mlp[0].weight.grad.any()


def test_sample_think_and_checkpoint_round_trip(qwen_dir, tmp_path):
    torch.manual_seed(1)
    model = CosFlyVLA(qwen_config(qwen_dir)).eval()
    inputs = process_window(window(3), model.config.processing)
    x0 = torch.randn(1, 8, 4, generator=torch.Generator().manual_seed(0))
    out = model.sample(inputs, think=True, max_think_tokens=3, x0=x0)
    assert out.box.shape == (1, 4) and out.chunk.shape == (1, 8, 4)
    assert torch.isfinite(out.chunk).all() and len(out.think_ids[0]) <= 3

    save_checkpoint(model, tmp_path / "ckpt")
    again = load_checkpoint(tmp_path / "ckpt").eval()
    out2 = again.sample(inputs, x0=x0)
    ref = model.sample(inputs, x0=x0)
    torch.testing.assert_close(out2.chunk, ref.chunk)
    torch.testing.assert_close(out2.box, ref.box)


def test_openvla_style_on_qwen_checkpoints_leave_the_frozen_base_out(qwen_dir, tmp_path):
    from cosfly_policy.policies.openvla_style import (
        OpenVLAStyle,
        OpenVLAStyleConfig,
        OpenVLAStylePolicy,
        load_openvla_checkpoint,
        save_openvla_checkpoint,
    )
    from safetensors.torch import load_file

    cfg = OpenVLAStyleConfig.tiny()
    cfg.vla = qwen_config(qwen_dir)
    torch.manual_seed(2)
    model = OpenVLAStyle(cfg)
    path = save_openvla_checkpoint(model, tmp_path / "ovla")
    stored = set(load_file(str(path / "model.safetensors")))
    base = {k for k in model.state_dict() if k.startswith("backbone.model.") and "lora_" not in k}
    assert base and not stored & base  # pretrained weights come back from model_path
    assert any("lora_B" in k for k in stored) and "backbone.query_embed" in stored
    w = window(4)
    a = OpenVLAStylePolicy(model).predict(w)
    b = OpenVLAStylePolicy(load_openvla_checkpoint(path)).predict(w)
    np.testing.assert_array_equal(a.chunk, b.chunk)
    np.testing.assert_array_equal(a.box, b.box)
