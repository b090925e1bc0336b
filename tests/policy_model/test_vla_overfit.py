"""A short overfit run of the whole model (TinyVL) on a handful of windows."""

from __future__ import annotations

import numpy as np
import torch
from cosfly_policy.models.cosfly_vla import CosFlyVLA, CosFlyVLAConfig
from cosfly_policy.models.cosfly_vla.processing import (
    collate,
    collate_targets,
    make_targets,
    process_window,
)
from vla_helpers import synthetic_window

THINKS = ["target moving right behind the parked car", None, "keep distance and yaw left", None]


def _batch(model: CosFlyVLA):
    rng = np.random.default_rng(0)
    inputs, targets = [], []
    for i in range(4):
        window, box = synthetic_window(10 + i)
        chunk = rng.uniform(-0.8, 0.8, (8, 4)) * np.array([5.0, 5.0, 2.0, np.radians(30.0)])
        inputs.append(process_window(window, model.config.processing))
        targets.append(
            make_targets(chunk, box, visible=i != 1, weight=1.0 + i % 2, think=THINKS[i])
        )
    return collate(inputs), collate_targets(targets)


def test_overfit_drives_all_losses_down():
    torch.manual_seed(0)
    config = CosFlyVLAConfig.tiny()
    config.loss.lm = 0.1
    model = CosFlyVLA(config)
    inputs, targets = _batch(model)

    def evaluate():
        model.eval()
        with torch.no_grad():
            losses = model(inputs, targets, generator=torch.Generator().manual_seed(123))
            x0 = torch.randn(4, 8, 4, generator=torch.Generator().manual_seed(7))
            chunk_err = (model.sample(inputs, x0=x0).chunk - targets.chunk).abs().mean()
        model.train()
        return losses.as_floats(), float(chunk_err)

    before, err_before = evaluate()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.0)
    # At a constant 1e-3 the last steps swing (box 1.57 at step 125, 2.08 at step 150 on one
    # 2-core machine, 1.40 or 1.63 on others), so the final point is a matter of the CPU's
    # float kernels; the last 50 steps decay the rate to a tenth, and it settles.
    decay = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda i: 1.0 if i < 100 else 1.0 - 0.9 * (i - 100) / 50
    )
    gen = torch.Generator().manual_seed(0)
    for _ in range(150):
        loss = model(inputs, targets, generator=gen)
        opt.zero_grad()
        loss.total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        decay.step()
    after, err_after = evaluate()
    # Measured (150 steps, the decay included): act 2.13 -> 1.41, box 1.97 -> 1.42,
    # vis 0.97 -> 0.003, lm 6.3 -> 0.87, sampled chunk error 0.83 -> 0.45. The flow and box
    # terms fall more slowly: the spans must first learn to tell the four windows apart,
    # and the box term stays the most sensitive to the float kernels, so its bound is looser.
    ratios = {"act": 0.75, "box": 0.88, "vis": 0.5, "lm": 0.5}
    for term, ratio in ratios.items():
        assert after[term] < ratio * before[term], (term, before[term], after[term])
    assert err_after < 0.65 * err_before, (err_before, err_after)
