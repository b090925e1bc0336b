"""The 256-bin action tokenizer of the OpenVLA-style baseline."""

from __future__ import annotations

import math

import numpy as np
import torch
from cosfly_policy.policies.action_tokenizer import ActionTokenizer
from cosfly_sim.limits import ACTION_HORIZON

torch.set_num_threads(1)
SCALES_WIRE = np.array([5.0, 5.0, 2.0, math.radians(30.0)])


def test_round_trip_within_one_bin():
    tok = ActionTokenizer()
    rng = np.random.default_rng(0)
    chunks = rng.uniform(-1, 1, size=(64, ACTION_HORIZON, 4)) * SCALES_WIRE
    tokens = tok.encode(chunks)
    assert tokens.shape == (64, ACTION_HORIZON * 4) and tokens.dtype == torch.long
    assert int(tokens.min()) >= 0 and int(tokens.max()) <= 255
    back = tok.decode(tokens)
    assert back.shape == chunks.shape
    err = np.abs(back - chunks) / SCALES_WIRE  # in normalised units
    assert err.max() <= tok.bin_width / 2 + 1e-6  # half a bin: the nearest centre


def test_bin_edges_and_saturation():
    tok = ActionTokenizer()
    x = torch.tensor([-1.0, -1.0 + 1e-6, 0.0, 1.0 - 1e-6, 1.0, 7.0, -7.0])
    assert tok.to_bins(x).tolist() == [0, 0, 128, 255, 255, 255, 0]
    assert torch.allclose(
        tok.from_bins(torch.tensor([0, 255])), torch.tensor([-1 + 1 / 256, 1 - 1 / 256])
    )


def test_tokens_are_row_major_dx_dy_dz_dyaw():
    tok = ActionTokenizer()
    chunk = np.zeros((ACTION_HORIZON, 4))
    chunk[0] = [5.0, -5.0, 0.0, math.radians(30.0)]  # +1, -1, 0, +1 normalised
    tokens = tok.encode(chunk)
    assert tokens[:4].tolist() == [255, 0, 128, 255]
    assert (tokens[4:] == 128).all()
