"""The runner's model view (``ClosedLoopRunner(view=...)``) feeds CosFly-VLA the inputs
it gets from the camera's 640x360 frames: the same crop, the same state rows, frames that
differ only by sampling; and the scene cues read the same street off either."""

from __future__ import annotations

import pytest
import torch
from cosfly_policy.interface import Window
from cosfly_policy.models.cosfly_vla.configuration import ProcessingConfig
from cosfly_policy.models.cosfly_vla.processing import process_window
from cosfly_policy.policies import make_policy, scene_cues
from cosfly_policy.runner import ClosedLoopRunner
from cosfly_sim.generation import sample_spec

FRAMES = 30  # the pre-roll and 5 decisions
CFG = ProcessingConfig()


@pytest.fixture(scope="module")
def windows():
    """(live, view) windows of the same decisions: two runners fly the same episode in
    lockstep with the expert, which reads no pixels, so both see the same states."""
    live = ClosedLoopRunner(privileged=True)
    view = ClosedLoopRunner(privileged=True, view=(160, 90))
    try:
        spec = sample_spec(live.env, "test", "downtown", 0, 3, planned_frames=FRAMES)
        expert = make_policy("expert")
        pairs = [(live.start(spec), view.start(spec))]
        while not live.done:
            chunk = expert.predict(pairs[-1][0]).chunk
            live.act(chunk)
            view.act(chunk)
            assert view.done == live.done
            if not live.done:
                pairs.append((live.window(), view.window()))
        return pairs
    finally:
        live.close()
        view.close()


def test_the_model_inputs_match_the_live_frames(windows):
    assert len(windows) == FRAMES // 5 - 1  # after the pre-roll
    for live, view in windows:
        assert view.frames.shape == (5, 90, 160, 3) and view.view_scale == 4
        a, b = process_window(live, CFG), process_window(view, CFG)
        assert view.crop_origin == tuple(
            round(float(v) * s) for v, s in zip(a.crop_box[0, :2], (640, 360), strict=True)
        )
        # Rendered on its own, pixel for pixel, but for the rasteriser's ties on an edge.
        assert float(((a.crop - b.crop).abs() > 1.5 / 255).float().mean()) < 1e-3
        assert torch.equal(a.crop_box, b.crop_box) and torch.equal(a.state, b.state)
        assert a.frames.shape == b.frames.shape == (1, 5, 3, 90, 160)
        # Sampled once per 4x4 block instead of averaged: a few percent, at edges.
        assert 0.0 < float((a.frames - b.frames).abs().mean()) < 0.05


def test_the_scene_cues_read_the_same_street_off_the_view(windows):
    for live, view in windows:
        left_a, right_a = scene_cues.skyline_openness(live.frames[-1])
        left_b, right_b = scene_cues.skyline_openness(view.frames[-1])
        assert abs(left_a - left_b) < 0.1 and abs(right_a - right_b) < 0.1
        masks = [scene_cues.asphalt_mask(w.frames[-1]) for w in (live, view)]
        assert masks[0].shape == masks[1].shape == (90, 160)
        assert (masks[0] == masks[1]).mean() > 0.9


def test_a_view_without_its_crop_or_with_a_stale_one_is_refused(windows):
    _, view = windows[-1]
    bare = Window(view.frames, view.prompt, view.poses, view.boxes, view.visible)
    with pytest.raises(ValueError, match="crop"):
        bare.validate()
    moved = Window(view.frames, view.prompt, view.poses, view.boxes, view.visible,
                   crop=view.crop, crop_origin=(view.crop_origin[0] + 8, view.crop_origin[1]))  # fmt: skip
    with pytest.raises(ValueError, match="crop: expected 96x96 at"):
        process_window(moved, CFG)
