"""Losses of eq. (loss): rectified-flow MSE, L1 + GIoU on b/1000 boxes, visibility BCE,
per-sample curriculum weights, and the think-token LM loss.

Per-sample losses are (B,) tensors; ``total_loss`` combines them as
mean_i w_i [lambda_a L_act + lambda_b L_box + lambda_v L_vis] + lambda_lm L_lm, with L_box
counted only on samples whose current box is known (normalised by their count).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from cosfly_policy.models.cosfly_vla.action_expert import VelocityFn
from cosfly_policy.models.cosfly_vla.configuration import LossWeights


def flow_matching_loss(
    velocity: VelocityFn,
    x1: torch.Tensor,
    generator: torch.Generator | None = None,
    x0: torch.Tensor | None = None,
    t: torch.Tensor | None = None,
) -> torch.Tensor:
    """Per-sample rectified-flow loss || v(x_t, t) - (x1 - x0) ||^2 (mean over elements),
    x_t = (1 - t) x0 + t x1, x0 ~ N(0, I), t ~ U[0, 1] (drawn from ``generator`` unless
    given). x1: (B, ...) -> (B,)."""
    b = x1.shape[0]
    if x0 is None:
        x0 = torch.randn(x1.shape, generator=generator, dtype=x1.dtype, device=x1.device)
    if t is None:
        t = torch.rand((b,), generator=generator, dtype=x1.dtype, device=x1.device)
    x0, t = x0.to(x1.device, x1.dtype), t.to(x1.device, x1.dtype)
    tb = t.view(b, *([1] * (x1.dim() - 1)))
    x_t = (1 - tb) * x0 + tb * x1
    err = velocity(x_t, t) - (x1 - x0)
    return err.pow(2).flatten(1).mean(1)


def generalized_iou(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """(B, 4) x1 y1 x2 y2 boxes -> (B,) GIoU in [-1, 1] (Rezatofighi et al. 2019)."""
    area_p = (pred[:, 2] - pred[:, 0]).clamp(min=0) * (pred[:, 3] - pred[:, 1]).clamp(min=0)
    area_t = (target[:, 2] - target[:, 0]).clamp(min=0) * (target[:, 3] - target[:, 1]).clamp(min=0)
    lt = torch.maximum(pred[:, :2], target[:, :2])
    rb = torch.minimum(pred[:, 2:], target[:, 2:])
    inter = (rb - lt).clamp(min=0).prod(-1)
    union = area_p + area_t - inter
    iou = inter / union.clamp(min=1e-9)
    hull = torch.maximum(pred[:, 2:], target[:, 2:]) - torch.minimum(pred[:, :2], target[:, :2])
    hull_area = hull.clamp(min=0).prod(-1)
    return iou - (hull_area - union) / hull_area.clamp(min=1e-9)


def box_loss(
    pred: torch.Tensor, target: torch.Tensor, l1_weight: float = 1.0, giou_weight: float = 1.0
) -> torch.Tensor:
    """Per-sample l1_weight * L1 (mean over coordinates) + giou_weight * (1 - GIoU) on
    b/1000 boxes."""
    l1 = (pred - target).abs().mean(-1)
    return l1_weight * l1 + giou_weight * (1 - generalized_iou(pred, target))


def visibility_loss(logits: torch.Tensor, visible: torch.Tensor) -> torch.Tensor:
    """Per-sample BCE of (B,) logits against (B,) 0/1 labels."""
    return F.binary_cross_entropy_with_logits(logits, visible.float(), reduction="none")


def lm_loss(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Mean cross-entropy over the supervised think tokens: logits (N, V), targets (N,).
    Zero (with a gradient path) when there is nothing to supervise."""
    if targets.numel() == 0:
        return logits.sum() * 0.0
    return F.cross_entropy(logits, targets)


@dataclass
class LossOutput:
    total: torch.Tensor
    act: torch.Tensor  # weighted batch means of the per-sample terms (for logging)
    box: torch.Tensor
    vis: torch.Tensor
    lm: torch.Tensor

    def as_floats(self) -> dict[str, float]:
        return {k: float(v.detach()) for k, v in self.__dict__.items()}


def total_loss(
    act: torch.Tensor,
    box: torch.Tensor,
    box_valid: torch.Tensor,
    vis: torch.Tensor,
    weight: torch.Tensor,
    lm: torch.Tensor,
    lambdas: LossWeights,
) -> LossOutput:
    """Combine per-sample (B,) terms with the bucket weights w_i and the lambdas."""
    w = weight.float()
    act_m = (w * act).mean()
    valid = box_valid.float()
    # where() rather than a product: a degenerate box on an unsupervised sample stays out.
    box_m = torch.where(valid > 0, w * box, 0.0).sum() / valid.sum().clamp(min=1.0)
    vis_m = (w * vis).mean()
    total = lambdas.act * act_m + lambdas.box * box_m + lambdas.vis * vis_m + lambdas.lm * lm
    return LossOutput(total, act_m, box_m, vis_m, lm)
