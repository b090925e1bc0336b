"""Expert-Guided Flow-Policy Optimisation (EG-FPO), paper section 4.3, pure torch.

The pieces, one function each, in the order the paper defines them:

- ``step_reward``: r_t = -w_d |d_t - d*| / d* + w_iou IoU(b_hat_t, b_t) + r_coll + r_succ;
- ``group_advantages``: A_i = (R_i - mean_G) / (std_G + eps) over the K online
  trajectories and the expert anchor of one start condition (population std), then
  ``broadcast_advantages`` copies A_i to every step of trajectory i;
- ``gaussian_log_prob``: log N(a; mu_theta(s), diag(sigma^2)) of a whole action chunk, the
  fixed-variance proxy around the deterministic flow mean;
- ``policy_ratio`` and ``clipped_surrogate``: the PPO ratio and clipped objective with
  delta = 0.2, plus dual clipping (Ye et al. 2020) that bounds the objective of a negative
  advantage from below by c * A, so one very unlikely action cannot dominate the update;
- ``approx_kl``: the KL early-stop statistic over the online steps only (the expert anchor
  is off-policy: its ratio measures how far the policy is from the expert, not from the
  behaviour policy, so it says nothing about the trust region).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


@dataclass
class RewardConfig:
    """Eq. (rl_reward). Terminal values are not given by the paper (configurable)."""

    standoff_m: float = 28.0  # d*
    w_distance: float = 1.0  # w_d
    w_iou: float = 0.5  # w_iou
    collision_penalty: float = -5.0  # r_coll, added on the step that collides
    success_bonus: float = 5.0  # r_succ, added on the last step of a successful episode


@dataclass
class EGFPOConfig:
    clip: float = 0.2  # delta
    dual_clip: float = 3.0  # c > 1; <= 0 turns dual clipping off
    kl_limit: float = 0.02  # approx KL over online steps that stops the update early
    adv_eps: float = 1e-6  # epsilon in the advantage denominator


# --- reward ----------------------------------------------------------------------------


def box_iou(pred: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """IoU of (..., 4) x1 y1 x2 y2 boxes -> (...). An empty box (no area) scores 0."""
    pred, truth = (
        torch.as_tensor(pred, dtype=torch.float64),
        torch.as_tensor(truth, dtype=torch.float64),
    )
    w = (
        torch.minimum(pred[..., 2], truth[..., 2]) - torch.maximum(pred[..., 0], truth[..., 0])
    ).clamp(min=0)
    h = (
        torch.minimum(pred[..., 3], truth[..., 3]) - torch.maximum(pred[..., 1], truth[..., 1])
    ).clamp(min=0)
    inter = w * h

    def area(b):
        return (b[..., 2] - b[..., 0]).clamp(min=0) * (b[..., 3] - b[..., 1]).clamp(min=0)

    union = area(pred) + area(truth) - inter
    return torch.where(union > 0, inter / union.clamp(min=1e-12), torch.zeros_like(union))


def step_reward(
    distance: torch.Tensor | float,
    iou: torch.Tensor | float,
    collision: torch.Tensor | bool = False,
    success: torch.Tensor | bool = False,
    cfg: RewardConfig | None = None,
) -> torch.Tensor:
    """Eq. (rl_reward) element-wise: distance d_t (m), IoU in [0, 1], terminal flags."""
    cfg = cfg or RewardConfig()
    d = torch.as_tensor(distance, dtype=torch.float64)
    r = -cfg.w_distance * (d - cfg.standoff_m).abs() / cfg.standoff_m
    r = r + cfg.w_iou * torch.as_tensor(iou, dtype=torch.float64)
    r = r + cfg.collision_penalty * torch.as_tensor(collision, dtype=torch.float64)
    return r + cfg.success_bonus * torch.as_tensor(success, dtype=torch.float64)


# --- advantages ------------------------------------------------------------------------


def group_advantages(returns: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Eq. (group_advantage): (G,) returns of one group -> (G,) advantages.

    The std is the population one (divide by |G|). A group whose returns are all equal
    (or a group of one) carries no preference and gets exact zeros, whatever eps is; a
    non-finite return makes every advantage NaN, which the trainer detects and skips."""
    returns = torch.as_tensor(returns, dtype=torch.float64)
    if not torch.all(torch.isfinite(returns)):
        return torch.full_like(returns, float("nan"))
    if returns.numel() < 2 or bool(torch.all(returns == returns[0])):
        return torch.zeros_like(returns)
    mean = returns.mean()
    std = ((returns - mean) ** 2).mean().sqrt()
    return (returns - mean) / (std + eps)


def broadcast_advantages(advantages: torch.Tensor, lengths: list[int]) -> torch.Tensor:
    """(G,) per-trajectory advantages and their step counts -> (sum(lengths),) per step."""
    return torch.repeat_interleave(
        torch.as_tensor(advantages), torch.as_tensor(lengths, dtype=torch.long)
    )


# --- likelihoods and the objective -----------------------------------------------------


def gaussian_log_prob(
    action: torch.Tensor, mean: torch.Tensor, sigma: float | torch.Tensor, rows: int = 0
) -> torch.Tensor:
    """log N(action; mean, diag(sigma^2)) summed over the chunk's first ``rows`` rows
    (0: the whole chunk).

    action, mean: (B, H_a, A) normalised chunks; sigma: a scalar or broadcastable to them.
    Returns (B,). Equals ``Normal(mean, sigma).log_prob(action)[:, :rows].sum((1, 2))``.
    The receding-horizon controller flies only row 0, so with ``rows=1`` the ratio and the
    KL see the noise that reached the world and none of the 7 rows that never did."""
    sigma = torch.as_tensor(sigma, dtype=mean.dtype, device=mean.device)
    z = (action - mean) / sigma
    per_dim = -0.5 * z * z - torch.log(sigma) - LOG_SQRT_2PI
    per_dim = per_dim.expand_as(mean) if per_dim.shape != mean.shape else per_dim
    return (per_dim[:, :rows] if rows else per_dim).flatten(1).sum(1)


def policy_ratio(logp_new: torch.Tensor, logp_old: torch.Tensor) -> torch.Tensor:
    """Eq. (policy_ratio): rho = exp(log pi_theta - log pi_theta_old), element-wise."""
    return torch.exp(logp_new - logp_old)


def clipped_surrogate(
    ratio: torch.Tensor, advantages: torch.Tensor, clip: float = 0.2, dual_clip: float = 3.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-step PPO objective (to maximise) and a bool mask of the clipped steps.

    A >= 0: min(rho A, clip(rho, 1 - delta, 1 + delta) A).
    A <  0: additionally max(., c A) with c = dual_clip > 1 (off when dual_clip <= 0)."""
    unclipped = ratio * advantages
    clipped = ratio.clamp(1.0 - clip, 1.0 + clip) * advantages
    objective = torch.minimum(unclipped, clipped)
    was_clipped = clipped < unclipped
    if dual_clip > 0:
        if dual_clip <= 1.0:
            raise ValueError(f"dual_clip must be > 1 (or <= 0 for off), got {dual_clip}")
        floor = dual_clip * advantages
        dual = (advantages < 0) & (objective < floor)
        objective = torch.where(dual, floor, objective)
        was_clipped = was_clipped | dual
    return objective, was_clipped


def approx_kl(logp_new: torch.Tensor, logp_old: torch.Tensor, online: torch.Tensor) -> torch.Tensor:
    """KL(old || new) estimate over the online steps only: mean((rho - 1) - log rho), the
    non-negative low-variance estimator (Schulman's k3). 0 when there is no online step."""
    online = online.bool()
    if not bool(online.any()):
        return torch.zeros((), dtype=logp_new.dtype)
    log_ratio = (logp_new - logp_old)[online]
    return (torch.exp(log_ratio) - 1.0 - log_ratio).mean()


@dataclass
class LossOutput:
    loss: torch.Tensor  # scalar, -mean objective over every step (online and expert)
    clip_fraction: float  # fraction of steps whose objective was clipped
    approx_kl: float  # over the online steps only
    ratio_mean: float


def egfpo_loss(
    logp_new: torch.Tensor,
    logp_old: torch.Tensor,
    advantages: torch.Tensor,
    online: torch.Tensor,
    cfg: EGFPOConfig | None = None,
) -> LossOutput:
    """Eq. (eg_fpo) over a batch of steps: (N,) log-probs, advantages and online mask."""
    cfg = cfg or EGFPOConfig()
    ratio = policy_ratio(logp_new, logp_old.detach())
    objective, clipped = clipped_surrogate(
        ratio, advantages.to(ratio.dtype), cfg.clip, cfg.dual_clip
    )
    with torch.no_grad():
        kl = float(approx_kl(logp_new, logp_old, online))
    return LossOutput(
        loss=-objective.mean(),
        clip_fraction=float(clipped.float().mean()),
        approx_kl=kl,
        ratio_mean=float(ratio.detach().mean()),
    )
