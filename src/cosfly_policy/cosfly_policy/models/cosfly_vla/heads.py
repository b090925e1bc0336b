"""Box and visibility heads (paper eq. box_vis_heads): 2-layer MLPs with GELU and
LayerNorm on the connector outputs."""

from __future__ import annotations

import torch
from torch import nn


def _mlp(in_size: int, hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(in_size, hidden), nn.GELU(), nn.LayerNorm(hidden), nn.Linear(hidden, out)
    )


class BoxHead(nn.Module):
    """mean(z_box) -> box x1 y1 x2 y2 as b/1000 in [0, 1].

    Parameterised as a centre c in (0, 1) and a half-size that is a fraction of the room
    to the nearer image edge, so every output is a valid box inside the image and the map
    is smooth (sorting raw corners instead flips boxes and trains far worse with GIoU on
    our ~8x20 px targets)."""

    def __init__(self, in_size: int, hidden: int) -> None:
        super().__init__()
        self.mlp = _mlp(in_size, hidden, 4)

    def forward(self, z_box: torch.Tensor) -> torch.Tensor:
        """(B, M_b, D) -> (B, 4)."""
        raw = torch.sigmoid(self.mlp(z_box.mean(1)))
        centre = raw[:, :2]
        half = torch.minimum(centre, 1 - centre) * raw[:, 2:]
        return torch.cat([centre - half, centre + half], -1)


class VisibilityHead(nn.Module):
    """z_vis_1 -> visibility logit (apply sigmoid for the probability)."""

    def __init__(self, in_size: int, hidden: int) -> None:
        super().__init__()
        self.mlp = _mlp(in_size, hidden, 1)

    def forward(self, z_vis: torch.Tensor) -> torch.Tensor:
        """(B, M_v, D) -> (B,) logits."""
        return self.mlp(z_vis[:, 0]).squeeze(-1)
