"""TinyVL: a small from-scratch causal vision-language transformer (backbone kind
``"tinyvl"``), the CPU default of CosFly-VLA.

Sequence of one sample (``backbone.py`` has the binding contract)::

    <bos> | 5 x (6 x 8) frame patches | 8 x 8 crop patches | 5 state tokens | prompt
          | [<think> trace </think>] | <boi_act> q*16 <eoi_act> <boi_box> q*16 <eoi_box>
          | <boi_vis> q <eoi_vis>

Frame patches are a strided-conv patch embedding of each 160x90 downscaled frame plus a
grid position and a frame-index embedding; the crop (96 px of the full-resolution current
frame around the last known box, processing.py) gets its own patch embedding plus a
projection of where the crop lies in the image, so small targets keep their pixels. State
tokens project the numeric state rows. All tokens share one learned position table and a
pre-norm GPT block stack with causal attention, so the query spans read everything before
them, the think block included. The LM head is tied to the token embedding.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from cosfly_policy.models.cosfly_vla.backbone import (
    BOUNDARY_TOKENS,
    QUERY_TOKEN,
    THINK_CLOSE,
    THINK_OPEN,
    Backbone,
    BackboneInputs,
    BackboneOutput,
    TextBatch,
    register_backbone,
)
from cosfly_policy.models.cosfly_vla.configuration import META_QUERY_KINDS, CosFlyVLAConfig
from cosfly_policy.models.cosfly_vla.pick import span_indices
from cosfly_policy.models.cosfly_vla.processing import num_state_features
from cosfly_policy.models.cosfly_vla.tokenizer import WordTokenizer

PIXEL_MEAN, PIXEL_STD = 0.45, 0.25


class CausalSelfAttention(nn.Module):
    def __init__(self, d: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)

    def forward(self, x: torch.Tensor, past: tuple[torch.Tensor, torch.Tensor] | None = None):
        """x (B, T, d); past keys/values (B, h, P, d/h) or None -> (B, T, d), (k, v)."""
        b, t, d = x.shape
        q, k, v = (
            z.view(b, t, self.heads, d // self.heads).transpose(1, 2)
            for z in self.qkv(x).chunk(3, -1)
        )
        if past is not None:
            k, v = torch.cat([past[0], k], 2), torch.cat([past[1], v], 2)
        p = self.dropout if self.training else 0.0
        if past is None:
            y = F.scaled_dot_product_attention(q, k, v, is_causal=True, dropout_p=p)
        elif t == 1:  # one new token sees the whole cache
            y = F.scaled_dot_product_attention(q, k, v, dropout_p=p)
        else:
            offset = k.shape[2] - t
            mask = torch.ones(t, k.shape[2], dtype=torch.bool, device=x.device).tril(offset)
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=p)
        return self.proj(y.transpose(1, 2).reshape(b, t, d)), (k, v)


class Block(nn.Module):
    def __init__(self, d: int, heads: int, mlp_ratio: float, dropout: float) -> None:
        super().__init__()
        self.ln1 = nn.LayerNorm(d)
        self.attn = CausalSelfAttention(d, heads, dropout)
        self.ln2 = nn.LayerNorm(d)
        hidden = int(d * mlp_ratio)
        self.mlp = nn.Sequential(
            nn.Linear(d, hidden), nn.GELU("tanh"), nn.Linear(hidden, d), nn.Dropout(dropout)
        )

    def forward(self, x, past=None):
        a, kv = self.attn(self.ln1(x), past)
        x = x + a
        return x + self.mlp(self.ln2(x)), kv


class _Segments:
    """Accumulates (embeddings, ids, valid, think-target) segments of a batch."""

    def __init__(self) -> None:
        self.emb, self.ids, self.valid, self.think = [], [], [], []

    def add(self, emb, ids, valid, think=None) -> None:
        self.emb.append(emb)
        self.ids.append(ids)
        self.valid.append(valid)
        self.think.append(torch.zeros_like(valid) if think is None else think)

    def cat(self):
        return (torch.cat(self.emb, 1), torch.cat(self.ids, 1), torch.cat(self.valid, 1),
                torch.cat(self.think, 1))  # fmt: skip


class TinyVL(Backbone):
    def __init__(self, config: CosFlyVLAConfig) -> None:
        super().__init__()
        c, proc = config.backbone.tinyvl, config.processing
        self.cfg, self.proc = c, proc
        self.tokenizer = WordTokenizer()
        self.hidden_size = d = c.hidden_size
        self.vocab_size = len(self.tokenizer)
        self.pad_id = self.tokenizer.pad_id
        tok = self.tokenizer.id
        self.ids = {
            "img": tok("<img>"), "state": tok("<state>"), "query": tok(QUERY_TOKEN),
            "think_open": tok(THINK_OPEN), "think_close": tok(THINK_CLOSE),
        }  # fmt: skip
        self.boundary_ids = {k: (tok(BOUNDARY_TOKENS[k][0]), tok(BOUNDARY_TOKENS[k][1]))
                             for k in META_QUERY_KINDS}  # fmt: skip
        self.query_counts = [config.queries.count(k) for k in META_QUERY_KINDS]

        (fh, fw), (ph, pw) = proc.frame_size, c.frame_patch
        if fh % ph or fw % pw or proc.crop_size % c.crop_patch:
            raise ValueError("TinyVL: patch sizes must divide frame_size and crop_size")
        n_frame, n_crop = (fh // ph) * (fw // pw), (proc.crop_size // c.crop_patch) ** 2
        self.frame_patch = nn.Conv2d(3, d, c.frame_patch, c.frame_patch)
        self.crop_patch = nn.Conv2d(3, d, c.crop_patch, c.crop_patch)
        self.frame_pos = nn.Parameter(torch.randn(n_frame, d) * 0.02)
        self.crop_pos = nn.Parameter(torch.randn(n_crop, d) * 0.02)
        self.frame_index = nn.Parameter(torch.randn(proc.frames, d) * 0.02)
        self.crop_box_proj = nn.Linear(5, d)
        self.state_proj = nn.Linear(num_state_features(proc), d)
        self.tok_emb = nn.Embedding(self.vocab_size, d)
        nn.init.normal_(self.tok_emb.weight, std=0.02)
        self.queries = nn.Parameter(torch.randn(sum(self.query_counts), d) * 0.02)
        self.pos_emb = nn.Parameter(torch.randn(c.max_positions, d) * 0.02)
        self.blocks = nn.ModuleList(
            Block(d, c.num_heads, c.mlp_ratio, c.dropout) for _ in range(c.num_layers)
        )
        self.norm = nn.LayerNorm(d)
        self.n_context = 1 + proc.frames * n_frame + n_crop + proc.frames

    # -- text ---------------------------------------------------------------------------
    def tokenize(self, prompts, thinks=None, state_texts=None) -> TextBatch:
        c = self.cfg
        prompt_ids = [self.tokenizer.encode(p)[: c.max_prompt_tokens] for p in prompts]
        prompt_ids_t, prompt_mask = self._pad(prompt_ids)
        if thinks is None or all(t is None for t in thinks):
            return TextBatch(prompt_ids_t, prompt_mask)
        # -1 leaves room for </think> in the max_think_tokens budget
        think_ids = [
            [] if t is None else self.tokenizer.encode(t)[: c.max_think_tokens - 1] for t in thinks
        ]
        think_t, think_mask = self._pad(think_ids)
        return TextBatch(prompt_ids_t, prompt_mask, think_t, think_mask)

    def _pad(self, seqs: Sequence[Sequence[int]]):
        width = max(1, max((len(s) for s in seqs), default=0))
        ids = torch.full((len(seqs), width), self.pad_id, dtype=torch.long)
        mask = torch.zeros((len(seqs), width), dtype=torch.bool)
        for i, s in enumerate(seqs):
            ids[i, : len(s)] = torch.tensor(s, dtype=torch.long)
            mask[i, : len(s)] = True
        return ids, mask

    def decode(self, ids) -> str:
        return self.tokenizer.decode(list(ids))

    def lm_logits(self, hidden: torch.Tensor) -> torch.Tensor:
        return hidden @ self.tok_emb.weight.T

    # -- sequence assembly --------------------------------------------------------------
    def _const(self, b: int, token_id: int, device) -> tuple[torch.Tensor, torch.Tensor]:
        ids = torch.full((b, 1), token_id, dtype=torch.long, device=device)
        return self.tok_emb(ids), ids

    def _context(self, inputs: BackboneInputs) -> _Segments:
        """Segments up to and including the prompt."""
        frames = (inputs.frames - PIXEL_MEAN) / PIXEL_STD
        b, k = frames.shape[:2]
        dev = frames.device
        seg = _Segments()
        ones = lambda n: torch.ones(b, n, dtype=torch.bool, device=dev)  # noqa: E731
        emb, ids = self._const(b, self.tokenizer.bos_id, dev)
        seg.add(emb, ids, ones(1))
        x = self.frame_patch(frames.flatten(0, 1)).flatten(2).transpose(1, 2)  # (BK, N, d)
        x = x + self.frame_pos
        x = (x.view(b, k, -1, self.hidden_size) + self.frame_index[None, :, None]).flatten(1, 2)
        seg.add(x, torch.full(x.shape[:2], self.ids["img"], device=dev), ones(x.shape[1]))
        crop = (inputs.crop - PIXEL_MEAN) / PIXEL_STD
        x = self.crop_patch(crop).flatten(2).transpose(1, 2) + self.crop_pos
        x = x + self.crop_box_proj(inputs.crop_box)[:, None]
        seg.add(x, torch.full(x.shape[:2], self.ids["img"], device=dev), ones(x.shape[1]))
        x = self.state_proj(inputs.state) + self.frame_index
        seg.add(x, torch.full(x.shape[:2], self.ids["state"], device=dev), ones(x.shape[1]))
        text = inputs.text
        seg.add(self.tok_emb(text.prompt_ids), text.prompt_ids, text.prompt_mask)
        return seg

    def _assemble(self, inputs: BackboneInputs):
        seg = self._context(inputs)
        b, dev = inputs.batch_size, inputs.frames.device
        text = inputs.text
        # A sample has a think block iff its think_mask row has a token (backbone.TextBatch).
        present = (
            text.think_mask.any(1)
            if text.think_mask is not None
            else torch.zeros(b, dtype=torch.bool, device=dev)
        )
        if bool(present.any()):
            emb, ids = self._const(b, self.ids["think_open"], dev)
            seg.add(emb, ids, present[:, None])
            mask = text.think_mask & present[:, None]
            seg.add(self.tok_emb(text.think_ids), text.think_ids, mask, think=mask)
            emb, ids = self._const(b, self.ids["think_close"], dev)
            seg.add(emb, ids, present[:, None], think=present[:, None])
        start = 0
        for kind, count in zip(META_QUERY_KINDS, self.query_counts, strict=True):
            boi, eoi = self.boundary_ids[kind]
            for token_id, q in ((boi, None), (None, count), (eoi, None)):
                if q is None:
                    emb, ids = self._const(b, token_id, dev)
                    seg.add(emb, ids, torch.ones(b, 1, dtype=torch.bool, device=dev))
                else:
                    emb = self.queries[start : start + q].expand(b, -1, -1)
                    ids = torch.full((b, q), self.ids["query"], device=dev)
                    seg.add(emb, ids, torch.ones(b, q, dtype=torch.bool, device=dev))
                    start += q
        return seg.cat()

    def _compact(self, emb, ids, valid, think):
        """Move each row's valid tokens to the front, keeping their order."""
        if bool(valid.all()):
            return emb, ids, valid, think
        order = (~valid).to(torch.uint8).argsort(dim=1, stable=True)
        length = int(valid.sum(1).max())
        order = order[:, :length]
        emb = emb.gather(1, order[..., None].expand(-1, -1, emb.shape[-1]))
        valid = valid.gather(1, order)
        ids = torch.where(valid, ids.gather(1, order), self.pad_id)
        think = think.gather(1, order) & valid
        return emb, ids, valid, think

    def _run(self, x: torch.Tensor, start: int = 0, past=None):
        if start + x.shape[1] > self.cfg.max_positions:
            raise ValueError(
                f"TinyVL: sequence of {start + x.shape[1]} tokens exceeds max_positions "
                f"{self.cfg.max_positions}"
            )
        x = x + self.pos_emb[start : start + x.shape[1]]
        cache = []
        for i, block in enumerate(self.blocks):
            x, kv = block(x, None if past is None else past[i])
            cache.append(kv)
        return self.norm(x), cache

    # -- Backbone API -------------------------------------------------------------------
    def forward(self, inputs: BackboneInputs) -> BackboneOutput:
        emb, ids, valid, think = self._compact(*self._assemble(inputs))
        hidden, _ = self._run(emb)
        spans = {kind: span_indices(ids, *self.boundary_ids[kind]) for kind in META_QUERY_KINDS}
        return BackboneOutput(hidden, ids, valid, spans, think, dict(self.boundary_ids))

    @torch.no_grad()
    def generate_think(self, inputs: BackboneInputs, max_new_tokens: int) -> list[list[int]]:
        seg = self._context(inputs)
        emb, ids, valid, _ = seg.cat()
        b, dev = inputs.batch_size, inputs.frames.device
        # Special and control tokens other than </think> can never appear in a trace.
        banned = torch.zeros(self.vocab_size, dtype=torch.bool, device=dev)
        banned[list(self.tokenizer.special_ids - {self.ids["think_close"]})] = True
        limit = min(max_new_tokens, self.cfg.max_think_tokens - 1)
        traces = []
        for i in range(b):
            row = emb[i : i + 1, valid[i]]
            open_emb = self.tok_emb.weight[self.ids["think_open"]][None, None]
            x = torch.cat([row, open_emb], 1)
            hidden, cache = self._run(x)
            pos, trace = x.shape[1], []
            for _ in range(limit):
                logits = self.lm_logits(hidden[0, -1]).masked_fill(banned, float("-inf"))
                token = int(logits.argmax())
                if token == self.ids["think_close"]:
                    break
                trace.append(token)
                hidden, cache = self._run(self.tok_emb.weight[token][None, None], pos, cache)
                pos += 1
            traces.append(trace)
        return traces


register_backbone("tinyvl", TinyVL)
