"""Box and visibility heads (paper eq. box_vis_heads): 2-layer MLPs with GELU and
LayerNorm on the connector outputs."""

from __future__ import annotations

import torch
from torch import nn


def _mlp(in_size: int, hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(in_size, hidden), nn.GELU(), nn.LayerNorm(hidden), nn.Linear(hidden, out)
    )


BOX_FRAMES = ("image", "crop")


class BoxHead(nn.Module):
    """mean(z_box) -> box x1 y1 x2 y2 as b/1000 in [0, 1].

    Parameterised as a centre c in (0, 1) and a half-size that is a fraction of the room
    to the nearer image edge, so every output is a valid box inside the image and the map
    is smooth (sorting raw corners instead flips boxes and trains far worse with GIoU on
    our ~8x20 px targets).

    ``frame`` "crop": where a box was known (the crop's flag), the centre is an offset of
    up to one crop size from the crop window's centre, so answering "where it was" is the
    head's zero and the pixels of the crop only have to say how far it moved. Trained in
    the image frame, the v6 head's horizontal centre explained none of the true centre's
    spread (R^2 0.00 on held-out decisions) although the last known box explains 0.96: it
    answered the image centre, which is where truth-history flights keep the target.
    Without a known box it falls back to the image frame."""

    def __init__(self, in_size: int, hidden: int, frame: str = "image") -> None:
        super().__init__()
        if frame not in BOX_FRAMES:
            raise ValueError(f"box frame must be one of {BOX_FRAMES}, got {frame!r}")
        self.frame = frame
        self.mlp = _mlp(in_size, hidden, 4)

    def forward(self, z_box: torch.Tensor, crop_box: torch.Tensor | None = None) -> torch.Tensor:
        """(B, M_b, D), crop_box (B, 5) x1 y1 x2 y2 on the 0-1 grid + known flag -> (B, 4)."""
        raw = torch.sigmoid(self.mlp(z_box.mean(1)))
        centre = raw[:, :2]
        if self.frame == "crop":
            if crop_box is None:
                raise ValueError("a crop-frame box head needs the crop window (crop_box)")
            size = crop_box[:, 2:4] - crop_box[:, :2]
            anchored = (crop_box[:, :2] + crop_box[:, 2:4]) / 2 + (2 * centre - 1) * size
            known = crop_box[:, 4:5] > 0.5
            centre = torch.where(known, anchored.clamp(1e-3, 1 - 1e-3), centre)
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
