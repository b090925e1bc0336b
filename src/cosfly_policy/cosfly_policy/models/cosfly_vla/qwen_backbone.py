"""Qwen3.5 as the CosFly-VLA backbone (backbone kind ``"qwen3_5"``), through transformers.

Loading: ``QwenBackboneConfig.model_path`` must be a local directory holding a
``Qwen3_5ForConditionalGeneration`` checkpoint (config.json, weights), its tokenizer and its
image-processor config (preprocessor_config.json), as ``save_pretrained`` writes them.
Every ``from_pretrained`` call passes ``local_files_only=True``: nothing is ever downloaded,
a missing or wrong directory fails at once with a message naming it.

Multi-frame input: each of the K frames and the current-frame crop is one image of the
Qwen3-VL processor's image path (the Qwen2-VL image processor, PIL backend): per image
``<|vision_start|>`` + ``<|image_pad|>`` x (grid_t * grid_h * grid_w / merge^2) +
``<|vision_end|>``, with ``mm_token_type_ids`` = 1 on the pads so the model's M-RoPE gets
each image its own 2-D positions. This is token for token what ``Qwen3VLProcessor`` builds
for a list of images; we assemble it from the processor's tokenizer and image processor
because the processor class itself also insists on a video processor, which needs
torchvision (not a dependency here), and because the text arrives already tokenized in a
``TextBatch``. A 90x160 frame becomes 96x160 px -> 6x10 patches -> 15 tokens; the 96 px
crop 9 tokens.

Sequence (backbone.py's binding layout)::

    [<|im_start|>user\\n]
    ("<0.0 seconds>" frame image) ... ("<2.0 seconds>" frame image)  ("current frame, crop
    around the target:" crop image)  state text  prompt
    [<|im_end|>\\n<|im_start|>assistant\\n]
    [<think> trace </think>]  <boi_act> q x16 <eoi_act> <boi_box> q x16 <eoi_box> <boi_vis> q <eoi_vis>

The chat wrappers are used only if the tokenizer has those tokens (real Qwen checkpoints).

Special tokens: ``backbone.SPECIAL_TOKENS`` not already in the vocabulary are added as
special tokens (real Qwen3.5 tokenizers already have ``<think>``/``</think>``), the
embeddings are resized, and the embeddings of the added tokens and of the 33 meta-query
slots are new trainable parameters of this module (``added_embed``, ``query_embed``):
they replace whatever the (frozen) embedding table holds at those positions.

LoRA (peft): r=16, alpha=32, dropout=0.05 on the modules named by
``QwenBackboneConfig.lora_targets`` (leaf names), matched only inside the language model's
decoder layers: ``model.language_model.layers.<i>.(self_attn|linear_attn|mlp).<name>``.
Qwen3.5 is hybrid: by default (``full_attention_interval`` 4) three of every four decoder
layers are Gated-DeltaNet linear-attention layers (``linear_attn``: in_proj_qkv, in_proj_z,
in_proj_b, in_proj_a, out_proj) and every fourth (layers 3, 7, 11, ...) is a full-attention
layer (``self_attn``: q_proj, k_proj, v_proj, o_proj). The default targets q/k/v/o
therefore cover exactly the ``self_attn`` projections of the full-attention layers and
nothing else: no linear-attention layer, no MLP, not the vision tower (whose attention is a
fused ``qkv``/``proj`` pair). Add e.g. ``in_proj_qkv`` and ``out_proj`` to the targets to
adapt the linear-attention layers too. ``lora_module_names()`` lists what got LoRA.
Everything else of Qwen is frozen.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from pathlib import Path

import torch
from cosfly_sim.limits import FRAME_DT
from torch import nn

from cosfly_policy.models.cosfly_vla.backbone import (
    BOUNDARY_TOKENS,
    QUERY_TOKEN,
    SPECIAL_TOKENS,
    THINK_CLOSE,
    THINK_OPEN,
    Backbone,
    BackboneInputs,
    BackboneOutput,
    TextBatch,
    register_backbone,
)
from cosfly_policy.models.cosfly_vla.configuration import (
    META_QUERY_KINDS,
    CosFlyVLAConfig,
    QwenBackboneConfig,
)

VISION_START, VISION_END, IMAGE_PAD = "<|vision_start|>", "<|vision_end|>", "<|image_pad|>"
CHAT_USER, CHAT_ASSISTANT = "<|im_start|>user\n", "<|im_end|>\n<|im_start|>assistant\n"
_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def lora_target_regex(targets: Sequence[str]) -> str:
    """peft ``target_modules`` regex: the given leaf names inside the language model's
    decoder layers only (never the vision tower)."""
    if not targets:
        raise ValueError("lora_targets: empty")
    names = "|".join(re.escape(t) for t in targets)
    return rf"model\.language_model\.layers\.\d+\.(?:self_attn|linear_attn|mlp)\.(?:{names})"


def load_local_qwen(model_path: str, dtype: str = "float32"):
    """(model, tokenizer, image_processor) from a local directory; never downloads."""
    from transformers import (
        AutoConfig,
        AutoImageProcessor,
        AutoTokenizer,
        Qwen3_5ForConditionalGeneration,
    )

    path = Path(model_path).expanduser() if model_path else None
    if path is None or not (path / "config.json").is_file():
        raise FileNotFoundError(
            f"Qwen3.5 backbone: {model_path!r} is not a local model directory with a "
            "config.json (set backbone.qwen.model_path; weights are never downloaded)"
        )
    if dtype not in _DTYPES:
        raise ValueError(f"backbone.qwen.torch_dtype: {dtype!r} not one of {sorted(_DTYPES)}")
    config = AutoConfig.from_pretrained(path, local_files_only=True)
    if config.model_type != "qwen3_5":
        raise ValueError(f"Qwen3.5 backbone: {path} holds a {config.model_type!r} model")
    model = Qwen3_5ForConditionalGeneration.from_pretrained(
        path, local_files_only=True, dtype=_DTYPES[dtype]
    )
    tokenizer = AutoTokenizer.from_pretrained(path, local_files_only=True)
    image_processor = AutoImageProcessor.from_pretrained(path, local_files_only=True, backend="pil")
    return model, tokenizer, image_processor


def _init_new_rows(model: nn.Module, old_rows: int) -> None:
    """Deterministic rows for tokens added after pretraining: the mean input embedding
    (never read as input here: ``added_embed`` replaces them) and zero output logits."""
    with torch.no_grad():
        embed = model.get_input_embeddings().weight
        embed[old_rows:] = embed[:old_rows].mean(0)
        head = model.get_output_embeddings()
        if head is not None and head.weight.data_ptr() != embed.data_ptr():
            head.weight[old_rows:] = 0.0


class QwenBackbone(Backbone):
    """Qwen3.5 + LoRA behind the CosFly-VLA backbone interface (see module docstring)."""

    def __init__(self, config: CosFlyVLAConfig) -> None:
        super().__init__()
        from peft import LoraConfig, get_peft_model

        qcfg: QwenBackboneConfig = config.backbone.qwen
        model, tokenizer, image_processor = load_local_qwen(qcfg.model_path, qcfg.torch_dtype)
        self.tokenizer, self.image_processor = tokenizer, image_processor
        self.merge_size = int(image_processor.merge_size)

        missing = [t for t in SPECIAL_TOKENS if t not in tokenizer.get_vocab()]
        if missing:
            tokenizer.add_special_tokens(
                {"additional_special_tokens": missing}, replace_extra_special_tokens=False
            )
            old_rows = model.get_input_embeddings().weight.shape[0]
            model.resize_token_embeddings(len(tokenizer), mean_resizing=False)
            _init_new_rows(model, old_rows)
        self.added_ids = [tokenizer.convert_tokens_to_ids(t) for t in missing]
        for part in model.parameters():
            part.requires_grad_(False)

        text_cfg = model.config.text_config
        self.hidden_size = int(text_cfg.hidden_size)
        self.vocab_size = len(tokenizer)
        pad = (
            tokenizer.pad_token_id if tokenizer.pad_token_id is not None else tokenizer.eos_token_id
        )
        self.pad_id = int(pad if pad is not None else 0)
        self.layer_types = list(text_cfg.layer_types)

        lora = LoraConfig(
            r=qcfg.lora_r,
            lora_alpha=qcfg.lora_alpha,
            lora_dropout=qcfg.lora_dropout,
            target_modules=lora_target_regex(qcfg.lora_targets),
            bias="none",
        )
        self.model = get_peft_model(model, lora)

        self.token_ids = {t: tokenizer.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS}
        self.image_pad_id = tokenizer.convert_tokens_to_ids(IMAGE_PAD)
        if self.image_pad_id != model.config.image_token_id:
            raise ValueError(
                f"Qwen3.5 backbone: tokenizer id of {IMAGE_PAD} ({self.image_pad_id}) is not the "
                f"model's image_token_id ({model.config.image_token_id}); mismatched checkpoint"
            )
        # The same id names as TinyVL (modeling.py reads ids["query"]).
        self.ids = {
            "img": self.image_pad_id, "query": self.token_ids[QUERY_TOKEN],
            "think_open": self.token_ids[THINK_OPEN], "think_close": self.token_ids[THINK_CLOSE],
        }  # fmt: skip
        self.boundary_ids = {
            k: tuple(self.token_ids[t] for t in BOUNDARY_TOKENS[k]) for k in META_QUERY_KINDS
        }
        self.vision_ids = (tokenizer.convert_tokens_to_ids(VISION_START),
                           tokenizer.convert_tokens_to_ids(VISION_END))  # fmt: skip
        vocab = tokenizer.get_vocab()
        has_chat = "<|im_start|>" in vocab and "<|im_end|>" in vocab
        self.chat_prefix = self._encode(CHAT_USER) if has_chat else []
        self.chat_suffix = self._encode(CHAT_ASSISTANT) if has_chat else []

        # Frame order as Qwen3-VL writes it for video ("<t seconds>" before each frame),
        # then the crop, so the model knows which image is which.
        k = config.processing.frames
        self.image_labels = [self._encode(f"<{i * FRAME_DT:.1f} seconds>") for i in range(k)]
        self.image_labels.append(self._encode("current frame, crop around the target:"))

        self.num_queries = {kind: config.queries.count(kind) for kind in META_QUERY_KINDS}
        embed = self._embed_table()
        std = float(embed.weight.std())
        self.query_embed = nn.Parameter(
            torch.randn(sum(self.num_queries.values()), self.hidden_size) * std
        )
        self.added_embed = nn.Parameter(torch.randn(len(self.added_ids), self.hidden_size) * std)

    # -- helpers --------------------------------------------------------------------------

    def _hf(self):
        """The wrapped Qwen3_5ForConditionalGeneration (with LoRA layers injected)."""
        return self.model.base_model.model

    def _embed_table(self) -> nn.Embedding:
        return self._hf().get_input_embeddings()

    def _encode(self, text: str) -> list[int]:
        return list(self.tokenizer(text, add_special_tokens=False)["input_ids"])

    def lora_module_names(self) -> list[str]:
        """Names (in the Qwen model) of the modules that carry LoRA adapters."""
        from peft.tuners.lora import LoraLayer

        return sorted(n for n, m in self._hf().named_modules() if isinstance(m, LoraLayer))

    def reloadable_state_keys(self) -> list[str]:
        """Keys of ``state_dict()`` that ``__init__`` rebuilds from ``model_path`` (the
        frozen pretrained Qwen weights, new vocabulary rows included, which are set
        deterministically), so checkpoints can leave them out and stay small."""
        return [k for k in self.state_dict() if k.startswith("model.") and "lora_" not in k]

    def set_lora_enabled(self, enabled: bool) -> None:
        """Switch the adapters on or off (the SFT warm-up trains with LoRA disabled)."""
        if enabled:
            self.model.enable_adapter_layers()
        else:
            self.model.disable_adapter_layers()
        for name, part in self.model.named_parameters():
            if "lora_" in name:
                part.requires_grad_(enabled)

    def _pad(self, rows: Sequence[Sequence[int]]) -> tuple[torch.Tensor, torch.Tensor]:
        width = max([len(r) for r in rows] + [1])
        ids = torch.full((len(rows), width), self.pad_id, dtype=torch.long)
        mask = torch.zeros((len(rows), width), dtype=torch.bool)
        for i, r in enumerate(rows):
            ids[i, : len(r)] = torch.tensor(list(r), dtype=torch.long)
            mask[i, : len(r)] = True
        return ids, mask

    # -- Backbone interface ---------------------------------------------------------------

    def tokenize(
        self,
        prompts: Sequence[str],
        thinks: Sequence[str | None] | None = None,
        state_texts: Sequence[str] | None = None,
    ) -> TextBatch:
        prompt_ids, prompt_mask = self._pad([self._encode(p) for p in prompts])
        batch = TextBatch(prompt_ids, prompt_mask)
        if thinks is not None and any(t is not None for t in thinks):
            batch.think_ids, batch.think_mask = self._pad(
                [self._encode(t) if t is not None else [] for t in thinks]
            )
        if state_texts is not None:
            batch.state_ids, batch.state_mask = self._pad([self._encode(s) for s in state_texts])
        return batch

    def decode(self, ids: Sequence[int]) -> str:
        return self.tokenizer.decode(list(ids), skip_special_tokens=False)

    def _images(self, inputs: BackboneInputs) -> tuple[torch.Tensor, torch.Tensor, list[list[int]]]:
        """pixel_values, image_grid_thw for all images (sample-major: K frames then the
        crop) and, per sample, the token count of each of its images."""
        frames = (inputs.frames.detach().float().clamp(0, 1) * 255).round().byte().cpu()
        crops = (inputs.crop.detach().float().clamp(0, 1) * 255).round().byte().cpu()
        images = []
        for b in range(frames.shape[0]):
            images.extend(f.permute(1, 2, 0).numpy() for f in frames[b])
            images.append(crops[b].permute(1, 2, 0).numpy())
        out = self.image_processor(images=images, return_tensors="pt")
        grid = out["image_grid_thw"]
        counts = (grid.prod(-1) // self.merge_size**2).tolist()
        per_image = len(images) // frames.shape[0]
        per_sample = [counts[b * per_image : (b + 1) * per_image] for b in range(frames.shape[0])]
        return out["pixel_values"], grid, per_sample

    def _context(self, inputs: BackboneInputs, b: int, image_counts: list[int]) -> list[int]:
        """Token ids of sample b up to (not including) the think block."""
        text = inputs.text
        vs, ve = self.vision_ids
        ids = list(self.chat_prefix)
        for label, n in zip(self.image_labels, image_counts, strict=True):
            ids += label + [vs] + [self.image_pad_id] * n + [ve]
        if text.state_ids is not None:
            ids += text.state_ids[b][text.state_mask[b]].tolist()
        else:
            ids += self._encode(inputs.state_text[b])
        ids += text.prompt_ids[b][text.prompt_mask[b]].tolist()
        return ids + list(self.chat_suffix)

    def _spans(self) -> list[int]:
        ids = []
        for kind in META_QUERY_KINDS:
            boi, eoi = BOUNDARY_TOKENS[kind]
            ids += [self.token_ids[boi]] + [self.ids["query"]] * self.num_queries[kind]
            ids += [self.token_ids[eoi]]
        return ids

    def _run(self, rows: list[list[int]], pixel_values: torch.Tensor, grid: torch.Tensor):
        """(B, L, d) final hidden states of right-padded rows; also (B, L) ids, mask."""
        device = self.query_embed.device
        ids, valid = self._pad(rows)
        ids, valid = ids.to(device), valid.to(device)
        embeds = self._embed_table()(ids)
        # The meta-query slots, in order act..., box..., vis..., get their own embeddings.
        is_query = ids == self.ids["query"]
        query_index = (is_query.cumsum(1) - 1).clamp(min=0) % self.query_embed.shape[0]
        embeds = torch.where(
            is_query[..., None], self.query_embed[query_index].to(embeds.dtype), embeds
        )
        if self.added_ids:
            lookup = torch.full((self.vocab_size,), -1, dtype=torch.long, device=device)
            lookup[torch.tensor(self.added_ids, device=device)] = torch.arange(
                len(self.added_ids), device=device
            )
            slot = lookup[ids]
            is_added = (slot >= 0) & ~is_query
            embeds = torch.where(
                is_added[..., None], self.added_embed[slot.clamp(min=0)].to(embeds.dtype), embeds
            )
        hf = self._hf()
        hf.model.rope_deltas = None  # M-RoPE offsets are recomputed for every new batch
        out = hf.model(
            input_ids=ids,
            inputs_embeds=embeds,
            attention_mask=valid.long(),
            pixel_values=pixel_values.to(device, embeds.dtype),
            image_grid_thw=grid.to(device),
            mm_token_type_ids=(ids == self.image_pad_id).long(),
            use_cache=False,
        )
        return out.last_hidden_state, ids, valid

    def forward(self, inputs: BackboneInputs) -> BackboneOutput:
        pixel_values, grid, image_counts = self._images(inputs)
        text = inputs.text
        rows, think_spans = [], []
        for b in range(inputs.batch_size):
            ids = self._context(inputs, b, image_counts[b])
            think = None
            if text.think_ids is not None and bool(text.think_mask[b].any()):
                trace = text.think_ids[b][text.think_mask[b]].tolist()
                ids.append(self.ids["think_open"])
                think = (len(ids), len(ids) + len(trace) + 1)  # trace + </think>
                ids += trace + [self.ids["think_close"]]
            ids += self._spans()
            rows.append(ids)
            think_spans.append(think)
        hidden, ids, valid = self._run(rows, pixel_values, grid)

        think_mask = torch.zeros_like(valid)
        for b, span in enumerate(think_spans):
            if span is not None:
                think_mask[b, span[0] : span[1]] = True
        span_positions = {}
        for kind in META_QUERY_KINDS:
            boi = self.boundary_ids[kind][0]
            start = (ids == boi).int().argmax(1) + 1
            span_positions[kind] = (
                start[:, None] + torch.arange(self.num_queries[kind], device=ids.device)[None]
            )
        return BackboneOutput(
            hidden, ids, valid, span_positions, think_mask, dict(self.boundary_ids)
        )

    def lm_logits(self, hidden: torch.Tensor) -> torch.Tensor:
        return self._hf().lm_head(hidden)

    @torch.no_grad()
    def generate_think(self, inputs: BackboneInputs, max_new_tokens: int) -> list[list[int]]:
        """Greedy traces, one sample at a time, recomputing the full sequence each token
        (the hybrid cache of Qwen3.5 is not worth the complexity at trace lengths here)."""
        pixel_values, grid, image_counts = self._images(inputs)
        per_sample = grid.shape[0] // inputs.batch_size
        traces = []
        for b in range(inputs.batch_size):
            rows = [self._context(inputs, b, image_counts[b]) + [self.ids["think_open"]]]
            sl = slice(b * per_sample, (b + 1) * per_sample)
            patches = grid[sl].prod(-1)
            first = int(grid[: b * per_sample].prod(-1).sum())
            pv = pixel_values[first : first + int(patches.sum())]
            trace: list[int] = []
            for _ in range(max_new_tokens):
                hidden, _, _ = self._run(rows, pv, grid[sl])
                token = int(self.lm_logits(hidden[0, -1]).argmax())
                if token == self.ids["think_close"]:
                    break
                trace.append(token)
                rows[0].append(token)
            traces.append(trace)
        return traces


def build_qwen_backbone(config: CosFlyVLAConfig) -> QwenBackbone:
    return QwenBackbone(config)


register_backbone("qwen3_5", build_qwen_backbone)

__all__ = ["QwenBackbone", "load_local_qwen", "lora_target_regex"]
