"""OpenVLA-style action tokenizer: 256 uniform bins per action dimension.

A wire chunk (H_a, 4) of dx dy dz (m) and dyaw (rad) is normalised by the paper's scales
(5 m, 5 m, 2 m, 30 deg), clipped to [-1, 1], and each value becomes the index of one of
``num_bins`` equal-width bins over [-1, 1]; decoding returns the bin centres. The
round-trip error is at most half a bin (1 / num_bins in normalised units) inside the range;
values outside it saturate at the edge bins. Tokens are row-major over the chunk, so the
8 x 4 chunk is the 32-token sequence dx_1 dy_1 dz_1 dyaw_1 dx_2 ... dyaw_8.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from cosfly_policy.models.cosfly_vla.configuration import ActionScales
from cosfly_policy.models.cosfly_vla.processing import ActionNormaliser


@dataclass(frozen=True)
class ActionTokenizer:
    num_bins: int = 256
    scales: tuple[float, float, float, float] = ActionScales().as_tuple()  # m, m, m, deg

    @property
    def normaliser(self) -> ActionNormaliser:
        return ActionNormaliser(self.scales)

    @property
    def bin_width(self) -> float:
        return 2.0 / self.num_bins

    # -- normalised [-1, 1] <-> bins ------------------------------------------------------

    def to_bins(self, x: torch.Tensor) -> torch.Tensor:
        """(...) normalised values -> (...) long bin indices in [0, num_bins)."""
        idx = torch.floor((x.clamp(-1.0, 1.0) + 1.0) / self.bin_width).long()
        return idx.clamp(0, self.num_bins - 1)

    def from_bins(self, idx: torch.Tensor) -> torch.Tensor:
        """(...) long bin indices -> (...) float bin centres in (-1, 1)."""
        return -1.0 + (idx.float() + 0.5) * self.bin_width

    # -- wire chunk <-> token sequence ----------------------------------------------------

    def encode(self, chunk: np.ndarray) -> torch.Tensor:
        """(..., H, 4) wire chunk (m, rad) -> (..., H * 4) long tokens."""
        x = self.normaliser.to_model(chunk)  # the one wire -> model conversion
        return self.to_bins(x).reshape(*x.shape[:-2], -1)

    def decode(self, tokens: torch.Tensor) -> np.ndarray:
        """(..., H * 4) tokens -> (..., H, 4) float32 wire chunk at the bin centres."""
        x = self.from_bins(torch.as_tensor(tokens))
        return self.normaliser.to_wire(x.reshape(*x.shape[:-1], -1, 4))
