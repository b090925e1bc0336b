"""OpenVLA-style baseline (policy id ``openvla-style``): discrete action tokens instead of
the flow-matching expert, on the same backbone, spans, connectors, box and visibility
heads as CosFly-VLA.

Each of the 8 x 4 action values is one of 256 uniform bins over the normalised range
[-1, 1] (action_tokenizer.py, scales 5 m, 5 m, 2 m, 30 deg). A small causal transformer
decodes the 32 tokens autoregressively, row-major (dx_1 dy_1 dz_1 dyaw_1 dx_2 ...),
conditioned on the connector output of the action span as a prefix:

    [z_act_1 ... z_act_16] <bos> a_1 ... a_31   ->   predicts a_1 ... a_32

With the config's ``action_expert.direct_pool`` > 0 the prefix gets one more token, an MLP
of the same direct features CosFly-VLA's expert reads with that setting (the pooled newest
frame and the state rows), so a fair baseline has the same inputs.

It trains with cross-entropy under teacher forcing and decodes greedily. This keeps
OpenVLA's defining choices (per-dimension 256-bin discretisation, autoregressive token
prediction, CE loss) while reading the same backbone hidden states as CosFly-VLA. Unlike
OpenVLA, the tokens are not decoded through the LLM's own vocabulary: the backbone
interface answers one pass per decision, so the token decoder is a head on the action
span (32 passes of a 2-layer head, not of the backbone).

Checkpoints follow models/cosfly_vla/checkpoint.py: a directory with ``model.safetensors``
and ``config.json`` (format ``cosfly-openvla-style``, version, config, normaliser,
tokenizer hash, metadata); loading a checkpoint of another config names the differences.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from cosfly_sim.limits import BOX_GRID
from torch import nn

from cosfly_policy.interface import Prediction, Window
from cosfly_policy.models.cosfly_vla.action_expert import direct_features, direct_size
from cosfly_policy.models.cosfly_vla.backbone import BackboneInputs, build_backbone
from cosfly_policy.models.cosfly_vla.checkpoint import (
    CheckpointError,
    _tokenizer_hash,
    check_config,
    check_tokenizer,
    read_checkpoint_doc,
    read_weights,
    write_checkpoint_dir,
)
from cosfly_policy.models.cosfly_vla.configuration import (
    META_QUERY_KINDS,
    CosFlyVLAConfig,
)
from cosfly_policy.models.cosfly_vla.connector import Connector
from cosfly_policy.models.cosfly_vla.heads import BoxHead, VisibilityHead
from cosfly_policy.models.cosfly_vla.losses import (
    LossOutput,
    box_loss,
    total_loss,
    visibility_loss,
)
from cosfly_policy.models.cosfly_vla.modeling import ModelOutput, scene_of
from cosfly_policy.models.cosfly_vla.pick import gather_positions
from cosfly_policy.models.cosfly_vla.processing import (
    ModelInputs,
    Targets,
    chunk_to_wire,
    num_scene_features,
    num_state_features,
    process_window,
)
from cosfly_policy.policies.action_tokenizer import ActionTokenizer
from cosfly_policy.policies.cosfly_vla_policy import action_prior, read_prior, served_axes
from cosfly_policy.policies.pursuit import PursuitConfig

FORMAT = "cosfly-openvla-style"


@dataclass
class TokenDecoderConfig:
    hidden_size: int = 128
    num_layers: int = 2
    num_heads: int = 4
    num_bins: int = 256


@dataclass
class OpenVLAStyleConfig:
    """``vla``: backbone, processing, spans, connectors, heads, scales and loss weights
    shared with CosFly-VLA (its action_expert section is unused); ``decoder``: the token
    head."""

    vla: CosFlyVLAConfig = field(default_factory=CosFlyVLAConfig)
    decoder: TokenDecoderConfig = field(default_factory=TokenDecoderConfig)

    @staticmethod
    def tiny() -> OpenVLAStyleConfig:
        return OpenVLAStyleConfig(
            vla=CosFlyVLAConfig.tiny(),
            decoder=TokenDecoderConfig(hidden_size=64, num_layers=2, num_heads=4),
        )

    def to_dict(self) -> dict[str, Any]:
        return {"vla": self.vla.to_dict(), "decoder": asdict(self.decoder)}

    @staticmethod
    def from_dict(data: dict[str, Any]) -> OpenVLAStyleConfig:
        unknown = sorted(set(data) - {"vla", "decoder"})
        if unknown:
            raise ValueError(f"unknown config field(s): {', '.join(unknown)}")
        try:
            decoder = TokenDecoderConfig(**data.get("decoder", {}))
        except TypeError as exc:
            raise ValueError(f"config field decoder: {exc}") from exc
        return OpenVLAStyleConfig(CosFlyVLAConfig.from_dict(data.get("vla", {})), decoder)


class ActionTokenDecoder(nn.Module):
    """Causal transformer over [prefix z_act ; <bos> ; action tokens] -> next-bin logits."""

    def __init__(
        self,
        in_size: int,
        prefix_len: int,
        num_tokens: int,
        cfg: TokenDecoderConfig,
        direct_size: int = 0,
    ) -> None:
        super().__init__()
        d = cfg.hidden_size
        self.num_tokens, self.num_bins = num_tokens, cfg.num_bins
        self.memory_proj = nn.Linear(in_size, d)
        # The direct features (the expert's direct path, action_expert.direct_features) as
        # one more prefix token, so the fair baseline reads what CosFly-VLA's expert reads.
        self.direct = None
        if direct_size > 0:
            self.direct = nn.Sequential(nn.Linear(direct_size, d), nn.SiLU(), nn.Linear(d, d))
            prefix_len += 1
        self.tok_emb = nn.Embedding(cfg.num_bins + 1, d)  # the last id is <bos>
        self.pos = nn.Parameter(torch.randn(prefix_len + num_tokens, d) * 0.02)
        layer = nn.TransformerEncoderLayer(
            d, cfg.num_heads, 4 * d, dropout=0.0, activation="gelu", batch_first=True,
            norm_first=True,
        )  # fmt: skip
        self.blocks = nn.TransformerEncoder(layer, cfg.num_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)
        self.out = nn.Linear(d, cfg.num_bins)

    def memory(self, z_act: torch.Tensor, direct: torch.Tensor | None = None) -> torch.Tensor:
        """z_act (B, M, D) [, direct (B, F)] -> (B, M [+ 1], d) the prefix."""
        memory = self.memory_proj(z_act)
        if self.direct is None:
            return memory
        if direct is None:
            raise ValueError("this token decoder reads direct features (direct_pool > 0)")
        return torch.cat([memory, self.direct(direct)[:, None]], 1)

    def logits(
        self, z_act: torch.Tensor, tokens: torch.Tensor, direct: torch.Tensor | None = None
    ) -> torch.Tensor:
        """z_act (B, M, D), tokens (B, T) with T < num_tokens given so far [, direct (B, F)]
        -> (B, T + 1, num_bins) logits of tokens 1..T+1."""
        memory = self.memory(z_act, direct)
        b, m = memory.shape[:2]
        bos = torch.full((b, 1), self.num_bins, dtype=torch.long, device=z_act.device)
        seq = torch.cat([memory, self.tok_emb(torch.cat([bos, tokens], 1))], 1)
        seq = seq + self.pos[: seq.shape[1]]
        n = seq.shape[1]
        causal = torch.triu(torch.full((n, n), float("-inf"), device=seq.device), diagonal=1)
        h = self.blocks(seq, mask=causal)
        return self.out(self.norm(h[:, m:]))

    def teacher_forced_logits(
        self, z_act: torch.Tensor, tokens: torch.Tensor, direct: torch.Tensor | None = None
    ) -> torch.Tensor:
        """tokens (B, N) ground truth -> (B, N, num_bins) logits, each from its prefix."""
        return self.logits(z_act, tokens[:, :-1], direct)

    @torch.no_grad()
    def greedy(self, z_act: torch.Tensor, direct: torch.Tensor | None = None) -> torch.Tensor:
        """(B, M, D) [, (B, F)] -> (B, num_tokens) long, one argmax token at a time."""
        tokens = torch.zeros((z_act.shape[0], 0), dtype=torch.long, device=z_act.device)
        for _ in range(self.num_tokens):
            nxt = self.logits(z_act, tokens, direct)[:, -1].argmax(-1, keepdim=True)
            tokens = torch.cat([tokens, nxt], 1)
        return tokens


class OpenVLAStyle(nn.Module):
    def __init__(self, config: OpenVLAStyleConfig) -> None:
        super().__init__()
        self.config = config
        vla = config.vla
        self.backbone = build_backbone(vla)
        d, dc = self.backbone.hidden_size, vla.connector.out_size
        self.connectors = nn.ModuleDict({k: Connector(d, vla.connector) for k in META_QUERY_KINDS})
        self.horizon, self.action_dim = vla.action_expert.horizon, vla.action_expert.action_dim
        proc, pool = vla.processing, vla.action_expert.direct_pool
        self.direct_pool = pool
        features = direct_size(proc.frame_size, proc.frames, num_state_features(proc), pool,
                               num_scene_features(proc))  # fmt: skip
        self.decoder = ActionTokenDecoder(
            dc, vla.queries.num_act, self.horizon * self.action_dim, config.decoder, features
        )
        self.box_head = BoxHead(dc, vla.heads.hidden_size, vla.heads.box_frame)
        self.vis_head = VisibilityHead(dc, vla.heads.hidden_size)
        self.tokenizer = ActionTokenizer(config.decoder.num_bins, vla.scales.as_tuple())
        self.normaliser = self.tokenizer.normaliser
        self.metadata: dict[str, Any] = {}  # a loaded checkpoint's (stage, prior geometry)

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def _encode(self, inputs: ModelInputs) -> dict[str, torch.Tensor]:
        """The connector outputs per span kind, and under "direct" the decoder's direct
        features when it reads them."""
        text = self.backbone.tokenize(inputs.prompt, None, inputs.state_text).to(self.device)
        inputs = inputs.to(self.device)
        out = self.backbone(
            BackboneInputs(
                inputs.frames, inputs.crop, inputs.crop_box, inputs.state, inputs.state_text, text
            )  # fmt: skip
        )
        z = {
            kind: self.connectors[kind](gather_positions(out.hidden, out.span_positions[kind]))
            for kind in META_QUERY_KINDS
        }
        if self.direct_pool > 0:
            scene = scene_of(self.config.vla, inputs)
            z["direct"] = direct_features(inputs.frames, inputs.state, self.direct_pool, scene)
        return z

    def forward(
        self, inputs: ModelInputs, targets: Targets, generator: torch.Generator | None = None
    ) -> LossOutput:
        """SFT losses: per-sample mean token CE (as L_act), L1 + GIoU, BCE. ``generator`` is
        accepted for CosFlyVLA.forward's signature; the token loss draws no noise."""
        z = self._encode(inputs)
        dev = self.device
        tokens = self.tokenizer.to_bins(targets.chunk.to(dev)).flatten(1)  # (B, 32)
        logits = self.decoder.teacher_forced_logits(z["act"], tokens, z.get("direct"))
        act = F.cross_entropy(logits.transpose(1, 2), tokens, reduction="none").mean(1)
        box = box_loss(
            self.box_head(z["box"], inputs.crop_box.to(dev)),
            targets.box.to(dev),
            l1_weight=self.config.vla.loss.box_l1,
            giou_weight=self.config.vla.loss.giou,
        )
        vis = visibility_loss(self.vis_head(z["vis"]), targets.visible.to(dev))
        no_lm = torch.zeros((), device=dev)  # this baseline has no think block
        return total_loss(
            act, box, targets.box_valid.to(dev), vis, targets.weight.to(dev), no_lm,
            self.config.vla.loss,
        )  # fmt: skip

    @torch.no_grad()
    def sample(self, inputs: ModelInputs) -> ModelOutput:
        """Greedy decode: box b/1000, visibility probability, normalised chunk at bin centres."""
        z = self._encode(inputs)
        tokens = self.decoder.greedy(z["act"], z.get("direct"))
        chunk = self.tokenizer.from_bins(tokens).view(-1, self.horizon, self.action_dim)
        return ModelOutput(
            box=self.box_head(z["box"], inputs.crop_box.to(self.device)),
            visibility=torch.sigmoid(self.vis_head(z["vis"])),
            chunk=chunk,
        )


class OpenVLAStylePolicy:
    """interface.Policy over an OpenVLAStyle model. With a processing config that reads the
    pursuit prior (a DAgger retrain, ``cosfly-train dagger --head tokens``), the tokens are
    the residual over the prior in the heading frame, as for CosFly-VLA."""

    name = "openvla-style"

    def __init__(
        self,
        model: OpenVLAStyle,
        device: str | torch.device = "cpu",
        prior_config: PursuitConfig | None = None,
        prior_overrides: Iterable[str] = (),
        residual_axes: Sequence[float] | None = None,
    ) -> None:
        self.model = model.to(device).eval()
        vla = model.config.vla
        self.prior = action_prior(vla.processing, model.metadata, prior_config, prior_overrides)
        # A factor per residual axis, as CosFlyVLAPolicy's (only over a prior).
        self.residual_axes = served_axes(model.metadata, residual_axes)

    def reset(self) -> None:
        if self.prior is not None:
            self.prior.reset()

    def predict(self, window: Window) -> Prediction:
        cfg = self.model.config.vla
        prior = read_prior(self.prior, window, cfg.processing, cfg.action_expert.horizon)
        inputs = process_window(window, cfg.processing, cfg.scales, prior)
        out = self.model.sample(inputs)
        answer = out.chunk[0].cpu()
        if cfg.processing.prior != "none":
            answer = answer * self.residual_axes
        chunk = chunk_to_wire(
            answer, window.poses[-1], cfg.processing, prior, self.model.normaliser
        )
        box = (out.box[0].cpu().double().numpy() * BOX_GRID).astype(np.float32)
        pred = Prediction(box=box, visibility=float(out.visibility[0]), chunk=chunk)
        if not pred.is_finite():
            return Prediction.hold("non-finite model output")
        return pred


# -- checkpoints ------------------------------------------------------------------------


def _reloadable_keys(model: nn.Module) -> set[str]:
    """State keys the backbone rebuilds from its own source (frozen pretrained Qwen
    weights come from backbone.qwen.model_path), so a checkpoint need not carry them."""
    fn = getattr(model.backbone, "reloadable_state_keys", None)
    return {f"backbone.{k}" for k in fn()} if fn is not None else set()


def save_openvla_checkpoint(
    model: OpenVLAStyle, path: str | Path, metadata: dict[str, Any] | None = None
) -> Path:
    skip = _reloadable_keys(model)
    state = {k: v for k, v in model.state_dict().items() if k not in skip}
    return write_checkpoint_dir(
        path,
        state,
        model.config.to_dict(),
        model.normaliser.to_dict(),
        _tokenizer_hash(model.config.vla),
        metadata,
        fmt=FORMAT,
    )


def load_openvla_checkpoint(
    path: str | Path,
    expected: OpenVLAStyleConfig | None = None,
    device: str | torch.device = "cpu",
) -> OpenVLAStyle:
    """Build the stored config's model and load its weights; raise CheckpointError naming
    what is wrong (missing/corrupt files, format, differing config fields, weights)."""
    path, doc = read_checkpoint_doc(path, fmt=FORMAT)
    try:
        config = OpenVLAStyleConfig.from_dict(doc["config"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: bad config ({exc})") from exc
    check_config(path, config.to_dict(), expected.to_dict() if expected is not None else None)
    check_tokenizer(path, doc, _tokenizer_hash(config.vla))
    model = OpenVLAStyle(config)
    skip = _reloadable_keys(model)
    own = {k: v for k, v in model.state_dict().items() if k not in skip}
    model.load_state_dict(read_weights(path, own), strict=False)
    model.metadata = dict(doc.get("metadata") or {})
    return model.to(device)
