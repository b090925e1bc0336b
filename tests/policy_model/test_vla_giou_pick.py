"""GIoU against hand-computed values; Pick returns exactly the tagged spans."""

from __future__ import annotations

import pytest
import torch
from cosfly_policy.models.cosfly_vla import CosFlyVLA, CosFlyVLAConfig
from cosfly_policy.models.cosfly_vla.backbone import BOUNDARY_TOKENS, QUERY_TOKEN
from cosfly_policy.models.cosfly_vla.losses import box_loss, generalized_iou
from cosfly_policy.models.cosfly_vla.pick import pick_span, span_indices
from cosfly_policy.models.cosfly_vla.processing import collate, process_window
from vla_helpers import PROMPT, synthetic_window


def test_giou_hand_computed():
    pred = torch.tensor([[0.0, 0, 2, 2], [0, 0, 1, 1], [0, 0, 1, 1], [0, 0, 4, 4]])
    target = torch.tensor([[1.0, 1, 3, 3], [0, 0, 1, 1], [2, 0, 3, 1], [1, 1, 2, 2]])
    # overlap 1, union 7, hull 9 | identical | disjoint: union 2, hull 3 | contained: 1/16
    expected = torch.tensor([1 / 7 - 2 / 9, 1.0, -1 / 3, 1 / 16])
    assert torch.allclose(generalized_iou(pred, target), expected, atol=1e-6)
    l1 = (pred - target).abs().mean(-1)
    assert torch.allclose(box_loss(pred, target), l1 + 1 - expected, atol=1e-6)


def test_pick_returns_the_tagged_span_at_any_offset():
    boi, eoi = 7, 8
    ids = torch.full((3, 20), 1)
    starts = [0, 5, 13]
    for row, s in enumerate(starts):
        ids[row, s], ids[row, s + 5] = boi, eoi  # four slots between
    hidden = torch.randn(3, 20, 6)
    picked = pick_span(hidden, ids, boi, eoi)
    assert picked.shape == (3, 4, 6)
    for row, s in enumerate(starts):
        assert torch.equal(picked[row], hidden[row, s + 1 : s + 5])


def test_pick_rejects_missing_or_unequal_spans():
    ids = torch.ones(2, 10, dtype=torch.long)
    ids[0, 1], ids[0, 4] = 7, 8
    with pytest.raises(ValueError, match="missing"):
        span_indices(ids, 7, 8)
    ids[1, 2], ids[1, 6] = 7, 8
    with pytest.raises(ValueError, match="differ"):
        span_indices(ids, 7, 8)


def test_tinyvl_spans_sit_between_their_tags_after_the_think_block():
    torch.manual_seed(0)
    model = CosFlyVLA(CosFlyVLAConfig.tiny()).eval()
    bb = model.backbone
    windows = [synthetic_window(0)[0], synthetic_window(1, prompt=PROMPT + " He is tall.")[0]]
    inputs = collate([process_window(w, model.config.processing) for w in windows])
    binputs = model.backbone_inputs(inputs, thinks=["the target is behind a tree", None])
    out = bb(binputs)
    query = bb.tokenizer.id(QUERY_TOKEN)
    close = bb.tokenizer.id("</think>")
    assert out.valid[0].all() and not out.valid[1].all()  # different lengths -> padding
    previous_end = torch.zeros(2, dtype=torch.long)
    for kind, count in (("act", 16), ("box", 16), ("vis", 1)):
        pos = out.span_positions[kind]
        boi, eoi = (bb.tokenizer.id(t) for t in BOUNDARY_TOKENS[kind])
        assert pos.shape == (2, count)
        for row in range(2):
            assert (out.input_ids[row, pos[row]] == query).all()
            assert out.input_ids[row, pos[row, 0] - 1] == boi
            assert out.input_ids[row, pos[row, -1] + 1] == eoi
            assert pos[row, 0] > previous_end[row]
        previous_end = pos[:, -1]
    # sample 0 has a think block, and it ends right before <boi_act>
    act0 = out.span_positions["act"][0, 0]
    assert out.input_ids[0, act0 - 2] == close
    assert close not in out.input_ids[1].tolist()
    # think_mask covers the trace and </think>, never a query or boundary
    masked = out.input_ids[0][out.think_mask[0]]
    assert masked[-1] == close and query not in masked.tolist()
    assert not out.think_mask[1].any()


def test_crop_frame_box_head_answers_the_crop_centre_at_zero_and_stays_in_the_image():
    from cosfly_policy.models.cosfly_vla.heads import BoxHead

    torch.manual_seed(0)
    head = BoxHead(8, 16, frame="crop")
    z = torch.randn(4, 3, 8)
    # Crop windows (0-1 grid) with the known flag: centred, at the right edge, unknown.
    crop_box = torch.tensor([[0.40, 0.30, 0.55, 0.57, 1.0], [0.85, 0.73, 1.0, 1.0, 1.0],
                             [0.10, 0.10, 0.25, 0.37, 1.0], [0.42, 0.37, 0.58, 0.63, 0.0]])  # fmt: skip
    torch.nn.init.zeros_(head.mlp[-1].weight)
    torch.nn.init.zeros_(head.mlp[-1].bias)  # the head's zero: every raw output 0.5
    box = head(z, crop_box)
    centre = (box[:, :2] + box[:, 2:]) / 2
    expected = (crop_box[:, :2] + crop_box[:, 2:4]) / 2
    assert torch.allclose(centre[:3], expected[:3], atol=1e-6)
    assert torch.allclose(centre[3], torch.tensor([0.5, 0.5]))  # no known box: image frame
    image = BoxHead(8, 16)  # the v1-v6 frame ignores the crop
    assert torch.equal(image(z), image(z, crop_box))
    # Any output is a valid box inside the image, including far from the crop.
    torch.nn.init.normal_(head.mlp[-1].weight, std=10.0)
    box = head(torch.randn(4, 3, 8), crop_box)
    assert bool((box >= 0).all() and (box <= 1).all())
    assert bool((box[:, 2:] >= box[:, :2]).all())
    with pytest.raises(ValueError, match="crop_box"):
        head(z)
    with pytest.raises(ValueError, match="box frame"):
        BoxHead(8, 16, frame="map")
