"""Shared helpers of the CosFly-VLA model tests: tiny configs and synthetic windows."""

from __future__ import annotations

import numpy as np
import torch
from cosfly_policy.interface import Window
from cosfly_sim.limits import HISTORY_FRAMES, IMAGE_HEIGHT, IMAGE_WIDTH

torch.set_num_threads(1)

PROMPT = "Track the pedestrian in the red jacket and dark trousers."


def synthetic_window(seed: int, prompt: str = PROMPT) -> Window:
    """A window with noisy grey frames and a red 8x20 px 'pedestrian' that walks right;
    its previous boxes are the truth of the previous frames."""
    rng = np.random.default_rng(seed)
    k = HISTORY_FRAMES
    frames = rng.integers(60, 120, (k, IMAGE_HEIGHT, IMAGE_WIDTH, 3), dtype=np.uint8)
    x0, y0 = int(rng.integers(100, 500)), int(rng.integers(100, 300))
    boxes = np.zeros((k, 4))
    for i in range(k):
        x = x0 + 6 * i
        frames[i, y0 : y0 + 20, x : x + 8] = (200, 30, 30)
        boxes[i] = np.array([x / IMAGE_WIDTH, y0 / IMAGE_HEIGHT, (x + 8) / IMAGE_WIDTH,
                             (y0 + 20) / IMAGE_HEIGHT]) * 1000.0  # fmt: skip
    yaw0 = rng.uniform(-np.pi, np.pi)
    poses = np.stack(
        [np.arange(k) * 0.8, np.zeros(k), np.full(k, 20.0), yaw0 + np.linspace(0, 0.2, k)], 1
    )
    visible = np.ones(k - 1, bool)
    return Window(frames, prompt, poses, boxes[:-1], visible, step=0, stamp=0.0), boxes[-1]


def wake_zero_inits(model: torch.nn.Module, seed: int = 0, std: float = 0.05) -> None:
    """Give the adaLN-Zero and zero-initialised output layers small random weights, so an
    untrained action expert's output depends on its conditioning (at init it is x0)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.action_expert.parameters():
            if p.dim() == 2 and not p.any():
                p.copy_(torch.randn(p.shape, generator=gen) * std)
