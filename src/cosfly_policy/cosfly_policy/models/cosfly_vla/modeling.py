"""CosFlyVLA: backbone -> Pick -> connectors -> action expert, box and visibility heads.

``forward(inputs, targets)`` returns the SFT losses (losses.LossOutput);
``sample(inputs)`` answers a batch of decisions in model units (ModelOutput). Wire units
stay outside: processing.py converts in both directions.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import nn

from cosfly_policy.models.cosfly_vla.action_expert import (
    ActionExpert,
    direct_features,
    direct_size,
)
from cosfly_policy.models.cosfly_vla.backbone import (
    BackboneInputs,
    BackboneOutput,
    TextBatch,
    build_backbone,
)
from cosfly_policy.models.cosfly_vla.configuration import META_QUERY_KINDS, CosFlyVLAConfig
from cosfly_policy.models.cosfly_vla.connector import Connector
from cosfly_policy.models.cosfly_vla.heads import BoxHead, VisibilityHead
from cosfly_policy.models.cosfly_vla.losses import (
    LossOutput,
    box_loss,
    flow_matching_loss,
    lm_loss,
    total_loss,
    visibility_loss,
)
from cosfly_policy.models.cosfly_vla.pick import gather_positions
from cosfly_policy.models.cosfly_vla.processing import (
    ActionNormaliser,
    ModelInputs,
    Targets,
    num_scene_features,
    num_state_features,
)


def scene_of(config: CosFlyVLAConfig, inputs) -> torch.Tensor | None:
    """The batch's scene readings where the config reads them (ValueError if missing)."""
    if not config.processing.scene_inputs:
        return None
    if inputs.scene is None:
        raise ValueError("this model reads scene inputs (processing.scene_inputs)")
    return inputs.scene


@dataclass
class SampleTerms:
    """Per-sample loss terms of a batch (B,) and the backbone pass they came from; the one
    place the losses are derived (``forward`` reduces them locally, training/objective.py
    reduces them globally under DDP)."""

    act: torch.Tensor
    box: torch.Tensor
    vis: torch.Tensor
    out: BackboneOutput


@dataclass
class ModelOutput:
    """Answers of a batch in model units."""

    box: torch.Tensor  # (B, 4) b/1000 in [0, 1]
    visibility: torch.Tensor  # (B,) probability
    chunk: torch.Tensor  # (B, H_a, 4) normalised action chunk
    think_ids: list[list[int]] | None = None  # generated traces, when asked for
    draws: torch.Tensor | None = None  # (B, K, H_a, 4) chunks from noise, when asked for


class CosFlyVLA(nn.Module):
    def __init__(self, config: CosFlyVLAConfig) -> None:
        super().__init__()
        self.config = config
        self.backbone = build_backbone(config)
        d, dc = self.backbone.hidden_size, config.connector.out_size
        self.connectors = nn.ModuleDict(
            {k: Connector(d, config.connector) for k in META_QUERY_KINDS}
        )
        proc, pool = config.processing, config.action_expert.direct_pool
        size = direct_size(proc.frame_size, proc.frames, num_state_features(proc), pool,
                           num_scene_features(proc))  # fmt: skip
        self.action_expert = ActionExpert(dc, config.action_expert, size)
        self.box_head = BoxHead(dc, config.heads.hidden_size, config.heads.box_frame)
        self.vis_head = VisibilityHead(dc, config.heads.hidden_size)
        self.normaliser = ActionNormaliser(config.scales.as_tuple())
        self.metadata: dict = {}  # a loaded checkpoint's free-form metadata (checkpoint.py)

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def backbone_inputs(
        self,
        inputs: ModelInputs,
        thinks: Sequence[str | None] | None = None,
        think_ids: Sequence[Sequence[int]] | None = None,
    ) -> BackboneInputs:
        """Tokenize with the backbone's tokenizer; ``think_ids`` (already tokenized traces,
        e.g. generated ones) take precedence over ``thinks`` (strings)."""
        text = self.backbone.tokenize(inputs.prompt, thinks, inputs.state_text)
        if think_ids is not None:
            text = _with_think_ids(text, think_ids, self.backbone.pad_id)
        inputs = inputs.to(self.device)
        return BackboneInputs(
            inputs.frames, inputs.crop, inputs.crop_box, inputs.state, inputs.state_text,
            text.to(self.device), inputs.scene,
        )  # fmt: skip

    def encode(self, binputs: BackboneInputs) -> tuple[dict[str, torch.Tensor], BackboneOutput]:
        """-> connector outputs z^(tau) {"act": (B, M_a, D), "box": ..., "vis": ...}."""
        out = self.backbone(binputs)
        z = {
            kind: self.connectors[kind](gather_positions(out.hidden, out.span_positions[kind]))
            for kind in META_QUERY_KINDS
        }
        return z, out

    def direct_inputs(self, binputs: BackboneInputs) -> torch.Tensor | None:
        """(B, F) what the action expert reads around the backbone, None without it."""
        pool = self.config.action_expert.direct_pool
        if pool <= 0:
            return None
        return direct_features(binputs.frames, binputs.state, pool, scene_of(self.config, binputs))

    def answer_heads(
        self, z: dict[str, torch.Tensor], binputs: BackboneInputs
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """-> box (B, 4) b/1000 and visibility probability (B,) from ``encode``'s connector
        outputs; the crop window comes along for a crop-frame box head (heads.py)."""
        box = self.box_head(z["box"], binputs.crop_box)
        return box, torch.sigmoid(self.vis_head(z["vis"]))

    def sample_terms(
        self,
        inputs: ModelInputs,
        targets: Targets,
        generator: torch.Generator | None = None,
        x0: torch.Tensor | None = None,
        t: torch.Tensor | None = None,
    ) -> SampleTerms:
        """Per-sample flow, box and visibility losses. x0 (B, H_a, A) and t (B,) are the
        flow noise and time (drawn from ``generator`` when not given)."""
        binputs = self.backbone_inputs(inputs, targets.think)
        z, out = self.encode(binputs)
        dev = self.device
        condition = self.action_expert.condition(z["act"], self.direct_inputs(binputs))
        act = flow_matching_loss(
            lambda x, tt: self.action_expert.velocity(x, tt, condition),
            targets.chunk.to(dev),
            generator,
            x0=x0,
            t=t,
        )
        lam = self.config.loss
        box = self.box_head(z["box"], binputs.crop_box)
        box = box_loss(box, targets.box.to(dev), lam.box_l1, lam.giou)
        vis = visibility_loss(self.vis_head(z["vis"]), targets.visible.to(dev))
        return SampleTerms(act, box, vis, out)

    def forward(
        self,
        inputs: ModelInputs,
        targets: Targets,
        generator: torch.Generator | None = None,
        x0: torch.Tensor | None = None,
        t: torch.Tensor | None = None,
    ) -> LossOutput:
        """The SFT loss of eq. (loss), averaged over this batch."""
        terms = self.sample_terms(inputs, targets, generator, x0, t)
        dev = self.device
        return total_loss(
            terms.act, terms.box, targets.box_valid.to(dev), terms.vis, targets.weight.to(dev),
            self.think_lm_loss(terms.out), self.config.loss,
        )  # fmt: skip

    def think_lm_loss(self, out: BackboneOutput) -> torch.Tensor:
        """Next-token loss on the think block, masked off the meta-query positions: the
        backbone's think_mask already excludes them; every span slot and boundary token is
        dropped again here, whatever the backbone, so control supervision never flows
        through the LM head."""
        meta = torch.zeros_like(out.think_mask)
        for kind, positions in out.span_positions.items():
            meta.scatter_(1, positions, True)
            for token_id in out.boundary_ids[kind]:
                meta |= out.input_ids == token_id
        mask = (out.think_mask & ~meta & out.valid)[:, 1:]
        hidden = out.hidden[:, :-1][mask]
        return lm_loss(self.backbone.lm_logits(hidden), out.input_ids[:, 1:][mask])

    def flow_start(self, batch: int, source: str) -> torch.Tensor | None:
        """x0 for ``sample``: (batch, H_a, A) zeros for "mean" (the flow's mean answer),
        None for "noise" (drawn per decision, the paper's sampling)."""
        if source == "noise":
            return None
        if source != "mean":
            raise ValueError(f"flow source: expected 'noise' or 'mean', got {source!r}")
        cfg = self.config.action_expert
        return torch.zeros((batch, cfg.horizon, cfg.action_dim), device=self.device)

    @torch.no_grad()
    def sample(
        self,
        inputs: ModelInputs,
        steps: int | None = None,
        generator: torch.Generator | None = None,
        think: bool = False,
        max_think_tokens: int = 64,
        x0: torch.Tensor | None = None,
        draws: int = 0,
        draw_steps: int | None = None,
    ) -> ModelOutput:
        """Answer a batch: optional greedy think block, then one backbone pass and
        ``steps`` (default config, 8) Euler steps of the action expert; with ``draws`` > 0
        also that many chunks from noise (``draw_steps`` Euler steps each) on the same
        pass."""
        think_ids = None
        if think:
            think_ids = self.backbone.generate_think(self.backbone_inputs(inputs), max_think_tokens)
        binputs = self.backbone_inputs(inputs, think_ids=think_ids)
        z, _ = self.encode(binputs)
        direct = self.direct_inputs(binputs)
        chunk = self.action_expert.sample(
            z["act"], steps, x0=x0, generator=generator, direct=direct
        )
        drawn = None
        if draws > 0:
            drawn = self.action_expert.sample_many(
                z["act"], draws, draw_steps, generator=generator, direct=direct
            )
        box, visibility = self.answer_heads(z, binputs)
        return ModelOutput(
            box=box,
            visibility=visibility,
            chunk=chunk,
            think_ids=think_ids,
            draws=drawn,
        )


def _with_think_ids(text: TextBatch, think_ids: Sequence[Sequence[int]], pad_id: int):
    width = max(1, max(len(t) for t in think_ids))
    ids = torch.full((len(think_ids), width), pad_id, dtype=torch.long)
    mask = torch.zeros((len(think_ids), width), dtype=torch.bool)
    for i, trace in enumerate(think_ids):
        ids[i, : len(trace)] = torch.tensor(list(trace), dtype=torch.long)
        mask[i, : len(trace)] = True
    return TextBatch(text.prompt_ids, text.prompt_mask, ids, mask, text.state_ids, text.state_mask)
