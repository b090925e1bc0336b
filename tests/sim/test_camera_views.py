"""The model view's two renders: a lower-resolution view of the whole field of view and a
full-resolution region through an off-axis frustum (what CosFly-VLA consumes, without
rendering the 640x360 frame)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from cosfly_sim.env import TrackingEnv
from cosfly_sim.generation import sample_spec

FRAMES = 10


@pytest.fixture(scope="module")
def spec():
    env = TrackingEnv(render=False)
    try:
        return sample_spec(env, "test", "downtown", 0, 5, planned_frames=FRAMES)
    finally:
        env.close()


def _fly(spec, view=None):
    """Every frame of the episode (the expert flies) and the env left at its end."""
    env = TrackingEnv(render=True, view=view)
    frames = env.reset(spec)
    while not env.done:
        frames += env.step(env.expert_chunk()[0]).frames
    return env, frames


def _pooled(image: np.ndarray, factor: int) -> np.ndarray:
    x = torch.from_numpy(image).permute(2, 0, 1).float()[None]
    return F.avg_pool2d(x, factor)[0].permute(1, 2, 0).numpy()


def test_a_region_is_exactly_the_newest_frames_pixels(spec):
    env, frames = _fly(spec)
    try:
        newest = frames[-1].image
        for x0, y0, w, h in [
            (272, 132, 96, 96),
            (0, 0, 96, 96),
            (544, 264, 96, 96),
            (10, 3, 40, 17),
        ]:
            region = env.render_region(x0, y0, w, h)
            assert region.shape == (h, w, 3) and region.dtype == np.uint8
            diff = np.abs(region.astype(int) - newest[y0 : y0 + h, x0 : x0 + w].astype(int))
            # Identical but for the rasteriser's ties: an edge pixel may take the triangle
            # beside it (seen: 2 values of 27,648 in a crop).
            assert (diff > 1).mean() < 1e-3 and (diff > 0).mean() < 1e-2, (x0, y0)
        with pytest.raises(ValueError, match="leaves the image"):
            env.render_region(600, 0, 96, 96)
    finally:
        env.close()


def test_a_view_samples_the_frame_once_per_view_pixel(spec):
    full_env, full = _fly(spec)
    full_env.close()
    errors = {}
    for view in ((640, 360), (320, 180), (160, 90)):
        env, frames = _fly(spec, view)
        env.close()
        assert [f.frame for f in frames] == [f.frame for f in full]
        factor = 640 // view[0]
        diffs = []
        for a, b in zip(frames, full, strict=True):
            assert a.image.shape == (view[1], view[0], 3) and a.image.dtype == np.uint8
            np.testing.assert_array_equal(a.uav_pose, b.uav_pose)  # the same flight
            diffs.append(np.abs(a.image.astype(np.float32) - _pooled(b.image, factor)).mean())
        errors[factor] = float(np.mean(diffs))
    assert errors[1] == 0.0  # the view at the camera's own size is its frame
    # Point sampling differs from the average only at edges: a few grey levels of 255,
    # growing with the factor (a flipped or misplaced view would be tens).
    assert 0.0 < errors[2] < errors[4] < 12.0, errors


def test_a_view_that_is_not_the_frame_divided_is_refused():
    with pytest.raises(ValueError, match="divided by one whole number"):
        TrackingEnv(render=True, view=(100, 90))
