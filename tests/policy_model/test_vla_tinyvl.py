"""TinyVL behaviour: causality, batching without leaks, cached greedy decoding."""

from __future__ import annotations

import torch
from cosfly_policy.models.cosfly_vla import CosFlyVLA, CosFlyVLAConfig
from cosfly_policy.models.cosfly_vla.processing import collate, process_window
from vla_helpers import PROMPT, synthetic_window, wake_zero_inits


def _model(seed: int = 0) -> CosFlyVLA:
    torch.manual_seed(seed)
    model = CosFlyVLA(CosFlyVLAConfig.tiny()).eval()
    wake_zero_inits(model, seed)
    return model


@torch.no_grad()
def test_spans_condition_on_the_think_block_and_the_context_does_not():
    model = _model()
    inputs = process_window(synthetic_window(0)[0], model.config.processing)
    a = model.backbone(model.backbone_inputs(inputs, ["target moving left behind the bus"]))
    b = model.backbone(model.backbone_inputs(inputs, ["target stopped near the tree"]))
    n = model.backbone.n_context  # everything before the prompt
    # Causal: nothing looks ahead. Not bit-equal: the two sequences differ in length, and
    # some CPUs' matmul kernels block (and so round) by the whole length.
    assert torch.allclose(a.hidden[:, :n], b.hidden[:, :n], atol=1e-5)
    act_a = a.hidden[0, a.span_positions["act"][0]]
    act_b = b.hidden[0, b.span_positions["act"][0]]
    assert not torch.allclose(act_a, act_b, atol=1e-4)


@torch.no_grad()
def test_a_sample_answers_the_same_alone_and_in_a_padded_batch():
    model = _model()
    w0, w1 = synthetic_window(0)[0], synthetic_window(1, prompt=PROMPT + " She carries a bag.")[0]
    single = process_window(w0, model.config.processing)
    batch = collate([single, process_window(w1, model.config.processing)])
    x0 = torch.randn(2, 8, 4, generator=torch.Generator().manual_seed(0))
    alone = model.sample(single, x0=x0[:1])
    both = model.sample(batch, x0=x0)
    assert not torch.allclose(alone.chunk[0], x0[0], atol=1e-3)  # the expert really acts
    assert torch.allclose(alone.chunk[0], both.chunk[0], atol=1e-5)
    assert torch.allclose(alone.box[0], both.box[0], atol=1e-5)
    assert torch.allclose(alone.visibility[0], both.visibility[0], atol=1e-5)


@torch.no_grad()
def test_cached_greedy_think_matches_the_full_forward():
    model = _model(1)
    inputs = process_window(synthetic_window(2)[0], model.config.processing)
    bb = model.backbone
    trace = bb.generate_think(model.backbone_inputs(inputs), max_new_tokens=6)[0]
    assert 1 <= len(trace) <= 6
    out = bb(model.backbone_inputs(inputs, think_ids=[trace]))
    positions = out.think_mask[0].nonzero().squeeze(1)[: len(trace)]
    logits = bb.lm_logits(out.hidden[0, positions - 1])
    banned = list(bb.tokenizer.special_ids - {bb.ids["think_close"]})
    logits[:, banned] = float("-inf")
    assert logits.argmax(-1).tolist() == trace
    assert isinstance(bb.decode(trace), str)


def test_sampling_is_seeded():
    model = _model()
    inputs = process_window(synthetic_window(0)[0], model.config.processing)
    r = [model.sample(inputs, generator=torch.Generator().manual_seed(s)).chunk for s in (4, 4, 5)]
    assert torch.equal(r[0], r[1]) and not torch.equal(r[0], r[2])
