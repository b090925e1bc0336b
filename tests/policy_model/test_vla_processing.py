"""processing.py: the one wire -> model conversion."""

from __future__ import annotations

import copy
import math
import re
from pathlib import Path

import cosfly_policy.models.cosfly_vla as vla_pkg
import numpy as np
import pytest
import torch
from cosfly_policy.models.cosfly_vla.configuration import ProcessingConfig
from cosfly_policy.models.cosfly_vla.processing import (
    STATE_FEATURES,
    ActionNormaliser,
    process_window,
)
from vla_helpers import synthetic_window

CFG = ProcessingConfig()


def test_yaw_is_converted_to_degrees_in_state_and_chunk():
    window, _ = synthetic_window(3)
    window.poses[:, 3] = [0.1, 0.2, 0.3, 0.4, math.radians(179.0)]
    window.poses[0, 3] = math.radians(-179.0)  # relative yaw must wrap: -358 deg -> +2 deg
    state = process_window(window, CFG).state[0]
    col = STATE_FEATURES.index("rel_dyaw")
    assert state[0, col] == pytest.approx(2.0 / 30.0, abs=1e-5)
    assert state[1, col] == pytest.approx((math.degrees(0.2) - 179.0) / 30.0, abs=1e-5)
    assert state[4, col] == 0.0
    norm = ActionNormaliser()
    chunk = np.tile([5.0, -2.5, 1.0, math.radians(30.0)], (8, 1))
    model_units = norm.to_model(chunk)
    assert torch.allclose(model_units, torch.tensor([1.0, -0.5, 0.5, 1.0]).expand(8, 4))
    assert np.allclose(norm.to_wire(model_units), chunk, atol=1e-6)


def test_degree_conversion_lives_only_in_processing():
    root = Path(vla_pkg.__file__).parent
    files = list(root.glob("*.py")) + [root.parents[1] / "policies" / "cosfly_vla_policy.py"]
    pattern = re.compile(r"degrees\(|radians\(|rad2deg|deg2rad|180\.0?\s*/\s*(math|np)\.pi")
    offenders = [f.name for f in files if pattern.search(f.read_text())]
    assert offenders == ["processing.py"]


def test_identical_frames_give_identical_tensors():
    window, _ = synthetic_window(5)
    a = process_window(window, CFG)
    b = process_window(copy.deepcopy(window), CFG)
    for name in ("frames", "crop", "crop_box", "state"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    assert a.state_text == b.state_text


def test_frames_are_area_downscaled_and_the_crop_holds_the_target():
    window, box = synthetic_window(6)
    inputs = process_window(window, CFG)
    expected = window.frames.reshape(5, 90, 4, 160, 4, 3).mean((2, 4)) / 255.0
    assert inputs.frames.shape == (1, 5, 3, 90, 160)
    assert torch.allclose(
        inputs.frames[0].permute(0, 2, 3, 1), torch.from_numpy(expected).float(), atol=1e-6
    )
    crop = inputs.crop[0]
    assert crop.shape == (3, 96, 96)
    red = (crop[0] > 0.7) & (crop[1] < 0.2)
    assert int(red.sum()) == 8 * 20  # the whole current-frame target is in the crop
    x1, y1, x2, y2, known = inputs.crop_box[0].tolist()
    assert (
        known == 1.0 and x2 - x1 == pytest.approx(96 / 640) and y2 - y1 == pytest.approx(96 / 360)
    )


def test_crop_falls_back_to_the_centre_without_a_known_box():
    window, _ = synthetic_window(7)
    window.boxes[:] = 0.0
    inputs = process_window(window, CFG)
    x1, y1, _, _, known = inputs.crop_box[0].tolist()
    assert known == 0.0
    assert x1 == pytest.approx((320 - 48) / 640) and y1 == pytest.approx((180 - 48) / 360)


@pytest.mark.parametrize("field", ["frames", "poses", "prompt"])
def test_malformed_windows_are_rejected_by_name(field):
    window, _ = synthetic_window(8)
    if field == "frames":
        window.frames = window.frames[:, :180]
    elif field == "poses":
        window.poses[2, 0] = np.nan
    else:
        window.prompt = "  "
    with pytest.raises(ValueError, match=field):
        process_window(window, CFG)
