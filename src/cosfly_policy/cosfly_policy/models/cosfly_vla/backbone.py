"""The backbone interface of CosFly-VLA: what every vision-language backbone provides.

Two backbones implement it: ``TinyVL`` (tinyvl.py, the CPU default, trained from scratch)
and Qwen3.5 through transformers (qwen_backbone.py, registered as kind ``"qwen3_5"``).
The heads (pick.py, connector.py, action_expert.py, heads.py) only ever see a
``BackboneOutput``, so a backbone can be swapped without touching them.

Data flow of one batch
----------------------
1. ``processing.process_window`` (the one wire -> model conversion) turns each
   ``interface.Window`` into a ``ModelInputs`` (frames, crop, state tensors, state text and
   the prompt string); ``processing.collate`` stacks them.
2. ``backbone.tokenize(prompts, thinks, state_texts)`` turns the strings into a
   ``TextBatch`` with the backbone's own tokenizer. ``thinks[i]`` is the reasoning trace
   *without* the ``<think>``/``</think>`` tags (the backbone adds them), or None.
3. ``backbone(BackboneInputs(model_inputs, text_batch))`` -> ``BackboneOutput``.

Sequence layout (binding for every backbone)
--------------------------------------------
Each sample is one causal sequence::

    [context: frames, crop, state, prompt in any backbone-specific order]
    [<think> t_1 ... t_n </think>]            # only if a think block is given
    <boi_act> q_act x M_a <eoi_act>
    <boi_box> q_box x M_b <eoi_box>
    <boi_vis> q_vis x M_v <eoi_vis>
    [<answer> ...]                             # optional; nothing reads it in CosFly-VLA

The boundary tokens are the strings in ``BOUNDARY_TOKENS``; each backbone adds them to its
vocabulary (Qwen: as added special tokens). The query slots ``q`` are learned embeddings
owned by the backbone (the paper's "newly introduced meta-query embeddings"); their ids in
``input_ids`` are ``QUERY_TOKEN`` placeholders. The spans come after the think block so,
with causal attention, the heads condition on the reasoning, and before ``<answer>`` so
they never see answer tokens. M_a, M_b, M_v come from ``config.queries`` (16/16/1).

Padding: samples of one batch may differ in length. A backbone returns the valid tokens of
each sample left-aligned (positions 0..lengths[i]-1) with padding after them; ``valid``
marks them. Span positions therefore differ per sample: ``pick.pick_span`` finds them from
the boundary ids in ``input_ids`` and ``span_positions`` carries the same indices.

Think tokens and the LM loss
----------------------------
``think_mask[i, p]`` is True where ``input_ids[i, p]`` is a think-block token the LM loss
supervises: the trace tokens and the closing ``</think>``, never ``<think>`` itself, never a
boundary or query token. The LM loss predicts ``input_ids[:, p]`` from
``lm_logits(hidden[:, p - 1])`` (losses.lm_loss). ``lm_logits`` is a method, not an output,
so a backbone with a large vocabulary computes logits only where the loss needs them.
``generate_think`` greedily decodes a trace after ``<think>`` (up to ``</think>`` or
``max_new_tokens``) from the same context; the caller then runs ``forward`` with it.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import nn

from cosfly_policy.models.cosfly_vla.configuration import META_QUERY_KINDS, CosFlyVLAConfig

THINK_OPEN, THINK_CLOSE, ANSWER = "<think>", "</think>", "<answer>"
QUERY_TOKEN = "<meta_query>"
BOUNDARY_TOKENS = {
    "act": ("<boi_act>", "<eoi_act>"),
    "box": ("<boi_box>", "<eoi_box>"),
    "vis": ("<boi_vis>", "<eoi_vis>"),
}
SPECIAL_TOKENS = (
    THINK_OPEN,
    THINK_CLOSE,
    ANSWER,
    QUERY_TOKEN,
    *(tok for kind in META_QUERY_KINDS for tok in BOUNDARY_TOKENS[kind]),
)
"""Tokens every backbone adds to its vocabulary."""


@dataclass
class TextBatch:
    """A batch of tokenized prompts and think traces (backbone's own token ids).

    prompt_ids:  (B, Lp) long, right-padded with ``pad_id``.
    prompt_mask: (B, Lp) bool, True on real tokens.
    think_ids:   (B, Lt) long trace tokens without <think>/</think>, or None for no block.
    think_mask:  (B, Lt) bool; an all-False row means that sample has no think block.
    state_ids / state_mask: (B, Ls) optional tokenized state text for backbones that read
                 the state history as words (Qwen); None for TinyVL, which embeds the
                 numeric state tokens of ``ModelInputs.state`` instead.
    """

    prompt_ids: torch.Tensor
    prompt_mask: torch.Tensor
    think_ids: torch.Tensor | None = None
    think_mask: torch.Tensor | None = None
    state_ids: torch.Tensor | None = None
    state_mask: torch.Tensor | None = None

    def to(self, device: torch.device | str) -> TextBatch:
        return TextBatch(*(None if t is None else t.to(device) for t in self.__dict__.values()))


@dataclass
class BackboneInputs:
    """Everything a backbone reads for one batch (see processing.ModelInputs for units).

    frames:     (B, K, 3, h, w) float32 in [0, 1], oldest first, at processing.frame_size.
    crop:       (B, 3, c, c) float32 in [0, 1], full-resolution crop of the current frame.
    crop_box:   (B, 5) crop window x1 y1 x2 y2 on the 0-1 grid (b/1000), and a flag that is
                1 when it is centred on a known box, 0 when no box was known.
    state:      (B, K, S) float32 normalised numeric state, one row per frame.
    state_text: the same state history as text, one string per sample (for LM backbones).
    text:       the tokenized prompt / think trace.
    scene:      (B, len(SCENE_FEATURES)) scene readings, or None; not read by the backbone,
                only by the action expert's direct path (processing.scene_inputs).
    """

    frames: torch.Tensor
    crop: torch.Tensor
    crop_box: torch.Tensor
    state: torch.Tensor
    state_text: list[str]
    text: TextBatch
    scene: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return self.frames.shape[0]


@dataclass
class BackboneOutput:
    """Final hidden states and where the meta-query spans are.

    hidden:         (B, L, d) final hidden states (after the backbone's final norm).
    input_ids:      (B, L) long token ids; non-text slots (image patches, state tokens,
                    query slots) hold placeholder ids, the boundary tokens their real ids.
    valid:          (B, L) bool, True on real (non-padding) positions.
    span_positions: {"act": (B, M_a), "box": (B, M_b), "vis": (B, M_v)} long indices into
                    L of the query slots strictly between each boi/eoi pair.
    think_mask:     (B, L) bool, positions the LM loss supervises (see module docstring).
    boundary_ids:   {"act": (boi_id, eoi_id), ...} the backbone's ids of the boundary tokens.
    """

    hidden: torch.Tensor
    input_ids: torch.Tensor
    valid: torch.Tensor
    span_positions: dict[str, torch.Tensor]
    think_mask: torch.Tensor
    boundary_ids: dict[str, tuple[int, int]]


class Backbone(nn.Module, ABC):
    """Abstract backbone. Implementations set ``hidden_size``, ``vocab_size`` and
    ``pad_id`` in ``__init__`` and implement the five methods below."""

    hidden_size: int
    vocab_size: int
    pad_id: int

    @abstractmethod
    def tokenize(
        self,
        prompts: Sequence[str],
        thinks: Sequence[str | None] | None = None,
        state_texts: Sequence[str] | None = None,
    ) -> TextBatch:
        """Tokenize a batch of prompts (and optional traces / state text)."""

    @abstractmethod
    def decode(self, ids: Sequence[int]) -> str:
        """Token ids back to text (used to show a generated think block)."""

    @abstractmethod
    def forward(self, inputs: BackboneInputs) -> BackboneOutput:
        """Encode the batch; see the module docstring for the sequence contract."""

    @abstractmethod
    def lm_logits(self, hidden: torch.Tensor) -> torch.Tensor:
        """(..., d) hidden states -> (..., vocab_size) next-token logits."""

    @abstractmethod
    def generate_think(self, inputs: BackboneInputs, max_new_tokens: int) -> list[list[int]]:
        """Greedy think traces (ids without the tags), one list per sample."""


BackboneBuilder = Callable[[CosFlyVLAConfig], Backbone]
_REGISTRY: dict[str, BackboneBuilder] = {}
_LAZY_MODULES = {
    "tinyvl": "cosfly_policy.models.cosfly_vla.tinyvl",
    "qwen3_5": "cosfly_policy.models.cosfly_vla.qwen_backbone",
}


def register_backbone(kind: str, builder: BackboneBuilder) -> None:
    """Make ``build_backbone`` construct ``kind`` with ``builder(config)``. Modules listed
    in ``_LAZY_MODULES`` register themselves at import (``register_backbone`` at the end of
    the module)."""
    _REGISTRY[kind] = builder


def build_backbone(config: CosFlyVLAConfig) -> Backbone:
    kind = config.backbone.kind
    if kind not in _REGISTRY and kind in _LAZY_MODULES:
        import importlib

        importlib.import_module(_LAZY_MODULES[kind])
    if kind not in _REGISTRY:
        raise ValueError(f"unknown backbone kind {kind!r}; known: {sorted(_LAZY_MODULES)}")
    return _REGISTRY[kind](config)
