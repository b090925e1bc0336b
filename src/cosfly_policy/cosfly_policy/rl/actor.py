"""The policy as RL sees it: a frozen observer and a trainable, differentiable action mean.

An ``RLActor`` splits a decision in two:

- ``observe(obs)`` (no gradients): everything frozen. For CosFly-VLA that is the backbone,
  the meta-query connectors and the box / visibility heads; it returns the action
  connector span z_act (the condition of the action expert) and the predicted box.
- ``mean(cond)`` (with gradients): mu_theta(s), the deterministic flow mean: the action
  expert integrated by Euler from x0 = 0, the mean of its N(0, I) source, so the chunk is a
  deterministic function of the state. Only ``trainable()`` gets gradients.

Rollouts store ``cond``, so the update never reruns the frozen backbone. With the action
expert's direct path (``direct_pool`` > 0) ``cond`` is the span flattened with the
decision's direct features after it, (M_a * D + F,), split again by ``mean``.
``load_trainable(state, version)`` is the hot reload: the serving policy takes the new
action-expert weights and the version counter every rollout is stamped with.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch
from cosfly_sim.limits import BOX_GRID
from torch import nn

from cosfly_policy.interface import Window
from cosfly_policy.models.cosfly_vla.action_expert import euler_sample
from cosfly_policy.policies.cosfly_vla_policy import CosFlyVLAPolicy


@dataclass
class Observed:
    """cond: (...) float32 condition of one state (no batch dim); box: (4,) 0-1000 grid
    predicted box of the current frame, or None for actors without a box head; prior:
    (H_a, 4) the decision's action-prior chunk (wire units), or None without a prior."""

    cond: torch.Tensor
    box: np.ndarray | None = None
    prior: np.ndarray | None = None


class RLActor(Protocol):
    version: int

    def observe(self, obs: Any) -> Observed: ...

    def mean(self, cond: torch.Tensor) -> torch.Tensor:
        """(B, ...) conditions -> (B, H_a, A) normalised mean chunks (differentiable)."""

    def to_wire(self, chunk: torch.Tensor) -> np.ndarray:
        """(H_a, A) normalised -> (H_a, A) wire units."""

    def to_model(self, chunk: np.ndarray) -> torch.Tensor:
        """(H_a, A) wire units -> (H_a, A) normalised."""

    def trainable(self) -> nn.Module: ...

    def load_trainable(self, state: dict[str, torch.Tensor], version: int) -> None: ...


def trainable_state(actor: RLActor) -> dict[str, torch.Tensor]:
    """A detached CPU copy of the trainable weights (what gets shipped to workers)."""
    return {k: v.detach().cpu().clone() for k, v in actor.trainable().state_dict().items()}


def hot_reload(policy: CosFlyVLAPolicy, state: dict[str, torch.Tensor], version: int) -> None:
    """Load new action-expert weights into a serving CosFlyVLAPolicy in place and stamp it
    with ``version`` (``policy.rl_version``); the rest of the model is untouched."""
    policy.model.action_expert.load_state_dict(state)
    policy.rl_version = int(version)


class VLAActor:
    """CosFly-VLA behind ``RLActor``; wraps (and hot-reloads) a serving CosFlyVLAPolicy.

    Freezes every parameter except the action expert's."""

    def __init__(self, policy: CosFlyVLAPolicy, flow_steps: int | None = None) -> None:
        # the actions are flown as served: the model's answer times the residual's gain
        self.gain = torch.as_tensor(policy.residual_gain(), dtype=torch.float32).cpu()
        if not bool((self.gain > 0).all()):
            raise ValueError(f"RL: the policy serves its residual at {self.gain.tolist()}; "
                             "every axis needs a gain above 0 to be trained")  # fmt: skip
        self.policy = policy
        self.model = policy.model
        self.flow_steps = flow_steps or policy.flow_steps
        for name, p in self.model.named_parameters():
            p.requires_grad_(name.startswith("action_expert."))
        self.version = getattr(policy, "rl_version", 0)
        self._pose, self._prior = None, None

    @torch.no_grad()
    def observe(self, window: Window) -> Observed:
        """Encode one decision. It also fixes the frame (heading) and the prior that
        ``to_wire`` / ``to_model`` use until the next ``observe``: a rollout converts the
        actions of the decision it just observed."""
        from cosfly_policy.models.cosfly_vla.processing import process_window

        cfg = self.model.config
        self._prior = self.policy.prior_inputs(window)
        self._pose = np.asarray(window.poses[-1], np.float64)
        inputs = process_window(window, cfg.processing, cfg.scales, self._prior)
        binputs = self.model.backbone_inputs(inputs)
        z, _ = self.model.encode(binputs)
        box = self.model.answer_heads(z, binputs)[0][0].cpu().numpy() * BOX_GRID
        cond = z["act"][0].detach().float().cpu()
        direct = self.model.direct_inputs(binputs)
        if direct is not None:
            cond = torch.cat([cond.flatten(), direct[0].detach().float().cpu()])
        prior = None if self._prior is None else np.asarray(self._prior.chunk, np.float64)
        return Observed(cond=cond, box=box.astype(np.float32), prior=prior)

    def mean(self, cond: torch.Tensor) -> torch.Tensor:
        expert = self.model.action_expert
        cond = cond.to(self.model.device)
        direct = None
        if expert.direct is not None:  # (B, M_a * D + F): the span, then the direct features
            width = cond.shape[1] - expert.direct[0].in_features
            cond, direct = cond[:, :width], cond[:, width:]
            cond = cond.reshape(cond.shape[0], -1, expert.pool_proj.in_features)
        condition = expert.condition(cond, direct)
        x0 = torch.zeros(
            (cond.shape[0], expert.cfg.horizon, expert.cfg.action_dim),
            dtype=cond.dtype,
            device=cond.device,
        )
        return euler_sample(lambda x, t: expert.velocity(x, t, condition), x0, self.flow_steps)

    def to_wire(self, chunk: torch.Tensor) -> np.ndarray:
        from cosfly_policy.models.cosfly_vla.processing import chunk_to_wire

        chunk = chunk * self.gain.to(chunk.device)
        if self._pose is None:
            return self.model.normaliser.to_wire(chunk)
        cfg = self.model.config.processing
        return chunk_to_wire(chunk, self._pose, cfg, self._prior, self.model.normaliser)

    def to_model(self, chunk: np.ndarray) -> torch.Tensor:
        from cosfly_policy.models.cosfly_vla.processing import chunk_to_model

        if self._pose is None:
            model = self.model.normaliser.to_model(chunk)
        else:
            cfg = self.model.config.processing
            model = chunk_to_model(chunk, self._pose, cfg, self._prior, self.model.normaliser)
        return model / self.gain.to(model.device)

    def trainable(self) -> nn.Module:
        return self.model.action_expert

    def load_trainable(self, state: dict[str, torch.Tensor], version: int) -> None:
        hot_reload(self.policy, state, version)
        self.version = int(version)
