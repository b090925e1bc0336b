"""The training objectives with data-parallel-exact reductions.

``CosFlyVLA.forward`` draws the flow noise for the whole batch from one generator and
averages over the local batch; under DDP that makes the loss depend on how the global batch
is split. Here the model's own per-sample terms (``CosFlyVLA.sample_terms``: rectified
flow, L1 + GIoU, visibility BCE; plus the think-token LM loss masked off the meta-query
positions) are reduced differently:

- the flow noise (x0, t) of each sample comes from a generator seeded by (seed, step,
  sample index), so it does not depend on which rank holds the sample;
- every mean is a sum over the local samples divided by the *global* count (all-reduced),
  multiplied by the world size because DDP averages gradients over ranks.

So 1 process and N processes give the same loss and the same update at the same global
batch. tests/training checks that ``sft_loss`` equals ``CosFlyVLA.forward`` given the same
noise, so the two cannot drift apart unnoticed.
"""

from __future__ import annotations

import torch
import torch.distributed as dist
from torch import nn

from cosfly_policy.models.cosfly_vla.modeling import CosFlyVLA
from cosfly_policy.models.cosfly_vla.processing import ModelInputs, Targets


def sample_noise(
    seed: int, step: int, indices: list[int], horizon: int, dim: int = 4
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample flow noise: x0 (B, horizon, dim) ~ N(0, I), t (B,) ~ U[0, 1]."""
    x0, t = [], []
    for index in indices:
        g = torch.Generator().manual_seed((seed * 1_000_003 + step * 7_919 + index) % 2**62)
        x0.append(torch.randn((horizon, dim), generator=g))
        t.append(torch.rand((1,), generator=g))
    return torch.stack(x0), torch.cat(t)


def _global_sum(value: torch.Tensor) -> torch.Tensor:
    value = value.detach().clone().float()
    if dist.is_available() and dist.is_initialized():
        dist.all_reduce(value)
    return value


def _world() -> int:
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def think_token_nll(model: CosFlyVLA, out) -> tuple[torch.Tensor, torch.Tensor]:
    """(sum of next-token NLL, token count) over the supervised think tokens, with the
    meta-query slots and boundary tokens masked off exactly as CosFlyVLA.think_lm_loss."""
    meta = torch.zeros_like(out.think_mask)
    for kind, positions in out.span_positions.items():
        meta.scatter_(1, positions, True)
        for token_id in out.boundary_ids[kind]:
            meta |= out.input_ids == token_id
    mask = (out.think_mask & ~meta & out.valid)[:, 1:]
    hidden = out.hidden[:, :-1][mask]
    targets = out.input_ids[:, 1:][mask]
    if targets.numel() == 0:
        return out.hidden.sum() * 0.0, torch.zeros((), device=out.hidden.device)
    logits = model.backbone.lm_logits(hidden)
    nll = nn.functional.cross_entropy(logits, targets, reduction="sum")
    return nll, torch.tensor(float(targets.numel()), device=nll.device)


def sft_loss(
    model: CosFlyVLA, inputs: ModelInputs, targets: Targets, x0: torch.Tensor, t: torch.Tensor
) -> dict[str, torch.Tensor]:
    """Eq. (loss) for the local batch with global normalisation; returns the terms
    ({"total", "act", "box", "vis", "lm"}; "total" is what to backpropagate)."""
    dev = model.device
    sample = model.sample_terms(inputs, targets, x0=x0, t=t)
    act, box, vis, out = sample.act, sample.box, sample.vis, sample.out
    lam = model.config.loss
    w, valid = targets.weight.to(dev).float(), targets.box_valid.to(dev).float()
    nll, tokens = (
        think_token_nll(model, out) if lam.lm > 0 else (act.sum() * 0.0, act.new_zeros(()))
    )

    counts = _global_sum(torch.stack([w.new_tensor(float(len(w))), valid.sum(), tokens.float()]))
    world = _world()
    n, n_valid, n_tok = counts[0], counts[1].clamp(min=1.0), counts[2].clamp(min=1.0)
    terms = {
        "act": (w * act).sum() / n,
        "box": torch.where(valid > 0, w * box, 0.0).sum() / n_valid,
        "vis": (w * vis).sum() / n,
        "lm": nll / n_tok,
    }
    total = lam.act * terms["act"] + lam.box * terms["box"] + lam.vis * terms["vis"]
    total = total + lam.lm * terms["lm"]
    terms["total"] = total * world  # DDP averages gradients over ranks
    return terms


def lm_only_loss(
    model: CosFlyVLA, inputs: ModelInputs, targets: Targets
) -> dict[str, torch.Tensor]:
    """CPT: next-token loss on the answer tokens (carried in the think slot, the one text
    span the backbone interface supervises), globally normalised."""
    binputs = model.backbone_inputs(inputs, targets.think)
    out = model.backbone(binputs)
    nll, tokens = think_token_nll(model, out)
    n_tok = _global_sum(tokens.reshape(1))[0].clamp(min=1.0)
    lm = nll / n_tok
    return {"total": lm * _world(), "lm": lm}


def token_loss(model, inputs: ModelInputs, targets: Targets) -> dict[str, torch.Tensor]:
    """The OpenVLA-style baseline's own loss (token CE, box, visibility). It averages over
    the local batch, so unlike the terms above it is exact under DDP only when every rank
    holds the same number of samples (true whenever batch_size divides by the ranks)."""
    losses = model(inputs, targets)
    terms = {k: getattr(losses, k) for k in ("act", "box", "vis", "lm")}
    world = _world()
    terms = {k: v / world for k, v in terms.items()}  # summed over ranks by reduce_for_log
    terms["total"] = losses.total
    return terms


class Objective(nn.Module):
    """Wraps the model so DDP sees one ``forward`` (its gradient hooks fire there).
    kind: "sft" (CosFly-VLA), "cpt" (LM only) or "tokens" (the OpenVLA-style baseline)."""

    def __init__(self, model: nn.Module, kind: str) -> None:
        super().__init__()
        self.model, self.kind = model, kind

    def forward(self, inputs, targets, x0=None, t=None) -> dict[str, torch.Tensor]:
        if self.kind == "cpt":
            return lm_only_loss(self.model, inputs, targets)
        if self.kind == "tokens":
            return token_loss(self.model, inputs, targets)
        return sft_loss(self.model, inputs, targets, x0, t)


def reduce_for_log(terms: dict[str, torch.Tensor]) -> dict[str, float]:
    """The global values of the terms (sums of the per-rank globally normalised parts)."""
    world = _world()
    out = {}
    for key, value in terms.items():
        v = _global_sum(value.reshape(1))[0]
        out[key] = float(v) / (world if key == "total" else 1.0)
    return out
