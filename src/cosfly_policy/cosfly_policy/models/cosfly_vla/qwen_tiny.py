"""Write a tiny, randomly initialised Qwen3.5 checkpoint directory (tests and benchmarks).

It has the real architecture (hybrid Gated-DeltaNet / full-attention decoder, the Qwen3.5
vision tower, M-RoPE) at toy sizes, a byte-level BPE tokenizer without merges (every byte
is one token) plus Qwen's vision tokens, and the Qwen2-VL image processor config, laid out
exactly as ``save_pretrained`` lays out a real checkpoint. Loading it goes through the same
local-only path (qwen_backbone.load_local_qwen) as real weights.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

QWEN_VISION_TOKENS = ("<|vision_start|>", "<|vision_end|>", "<|image_pad|>", "<|video_pad|>")


@dataclass
class TinyQwenSpec:
    hidden_size: int = 64
    num_layers: int = 4  # with full_attention_interval 4: layers 0-2 linear, layer 3 full
    full_attention_interval: int = 4
    num_heads: int = 4
    num_kv_heads: int = 2
    head_dim: int = 16
    intermediate_size: int = 128
    vision_depth: int = 2
    vision_hidden: int = 32
    seed: int = 0


def write_tiny_qwen(path: str | Path, spec: TinyQwenSpec | None = None) -> Path:
    """Create the checkpoint directory at ``path`` and return it."""
    from tokenizers import pre_tokenizers
    from transformers import Qwen3_5Config, Qwen3_5ForConditionalGeneration
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import (
        Qwen2VLImageProcessorPil,
    )
    from transformers.models.qwen3_5.tokenization_qwen3_5 import Qwen3_5Tokenizer

    spec = spec or TinyQwenSpec()
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)

    vocab = {"<|endoftext|>": 0}
    for ch in sorted(pre_tokenizers.ByteLevel.alphabet()):
        vocab[ch] = len(vocab)
    tokenizer = Qwen3_5Tokenizer(vocab=vocab, merges=[])
    tokenizer.add_special_tokens({"additional_special_tokens": list(QWEN_VISION_TOKENS)})
    image_id, video_id, start_id, end_id = tokenizer.convert_tokens_to_ids(
        ["<|image_pad|>", "<|video_pad|>", "<|vision_start|>", "<|vision_end|>"]
    )
    config = Qwen3_5Config(
        text_config=dict(
            vocab_size=len(tokenizer),
            hidden_size=spec.hidden_size,
            intermediate_size=spec.intermediate_size,
            num_hidden_layers=spec.num_layers,
            num_attention_heads=spec.num_heads,
            num_key_value_heads=spec.num_kv_heads,
            head_dim=spec.head_dim,
            linear_key_head_dim=spec.head_dim,
            linear_value_head_dim=spec.head_dim,
            linear_num_key_heads=spec.num_kv_heads,
            linear_num_value_heads=spec.num_heads,
            full_attention_interval=spec.full_attention_interval,
            max_position_embeddings=4096,
            rope_parameters={
                "rope_type": "default",
                "rope_theta": 10000.0,
                "mrope_section": [2, 1, 1],
                "mrope_interleaved": True,
                "partial_rotary_factor": 0.25,
            },
        ),
        vision_config=dict(
            depth=spec.vision_depth,
            hidden_size=spec.vision_hidden,
            intermediate_size=2 * spec.vision_hidden,
            num_heads=2,
            patch_size=16,
            spatial_merge_size=2,
            temporal_patch_size=2,
            out_hidden_size=spec.hidden_size,
            num_position_embeddings=64,
        ),
        image_token_id=image_id,
        video_token_id=video_id,
        vision_start_token_id=start_id,
        vision_end_token_id=end_id,
    )
    torch.manual_seed(spec.seed)
    model = Qwen3_5ForConditionalGeneration(config)
    model.save_pretrained(path)
    tokenizer.save_pretrained(path)
    Qwen2VLImageProcessorPil(patch_size=16, temporal_patch_size=2, merge_size=2).save_pretrained(
        path
    )
    return path


def time_tiny_qwen(repeats: int = 20, seed: int = 0, spec: TinyQwenSpec | None = None) -> dict:
    """Latency of the tiny Qwen3.5 path for bench/policy_latency.py: one decision (batch
    of one window: 5 frames + crop + state + prompt + spans) through the backbone alone
    (``backbone_*``) and through CosFlyVLA.sample with 8 Euler steps (``decision_*``).
    Returns milliseconds (p50, p95) and parameter counts; uses the current torch threads."""
    import tempfile
    import time

    import numpy as np

    from cosfly_policy.interface import Window
    from cosfly_policy.models.cosfly_vla.configuration import CosFlyVLAConfig
    from cosfly_policy.models.cosfly_vla.modeling import CosFlyVLA
    from cosfly_policy.models.cosfly_vla.processing import process_window

    rng = np.random.default_rng(seed)
    window = Window(
        frames=rng.integers(0, 255, (5, 360, 640, 3), dtype=np.uint8),
        prompt="Follow the pedestrian in the red jacket and dark trousers.",
        poses=np.column_stack([np.arange(5.0), np.zeros(5), np.full(5, 12.0), np.zeros(5)]),
        boxes=np.tile([480.0, 400.0, 500.0, 460.0], (4, 1)),
        visible=np.ones(4, bool),
    )
    with tempfile.TemporaryDirectory() as tmp:
        cfg = CosFlyVLAConfig.tiny()
        cfg.backbone.kind = "qwen3_5"
        cfg.backbone.qwen.model_path = str(write_tiny_qwen(tmp, spec))
        torch.manual_seed(seed)
        model = CosFlyVLA(cfg).eval()
        inputs = process_window(window, cfg.processing)
        binputs = model.backbone_inputs(inputs)

        def timed(fn) -> list[float]:
            fn()  # warm-up
            out = []
            for _ in range(repeats):
                start = time.perf_counter()
                fn()
                out.append((time.perf_counter() - start) * 1e3)
            return out

        with torch.no_grad():
            backbone = timed(lambda: model.backbone(binputs))
            decision = timed(lambda: model.sample(process_window(window, cfg.processing)))
        n_params = sum(p.numel() for p in model.parameters())
        n_train = sum(p.numel() for p in model.parameters() if p.requires_grad)
    pct = lambda xs, q: float(np.percentile(xs, q))  # noqa: E731
    return {
        "backbone_p50_ms": pct(backbone, 50), "backbone_p95_ms": pct(backbone, 95),
        "decision_p50_ms": pct(decision, 50), "decision_p95_ms": pct(decision, 95),
        "params": n_params, "trainable_params": n_train,
    }  # fmt: skip
