"""One dataclass config per stage of the recipe, and what each stage trains.

Stages, in order (``cosfly-train all`` runs them all), each starting from the previous
stage's checkpoint:

| stage       | data                                  | trains (TinyVL)                         | trains (Qwen3.5)                 |
| ----------- | ------------------------------------- | --------------------------------------- | -------------------------------- |
| cpt         | cpt.jsonl, LM loss on the answers     | the whole backbone (vision included)    | the whole backbone, LoRA off     |
| sft-warmup  | sft.jsonl natural windows             | heads, connectors, meta-query embeddings; backbone frozen | same, LoRA off |
| sft-natural | sft.jsonl natural windows             | + the top ``top_blocks`` backbone blocks and final norm (TinyVL has no LoRA: the top blocks are its adapted part) | + LoRA (q/k/v/o) |
| sft-hard    | sft.jsonl + miner, CurriculumSampler  | as sft-natural                          | as sft-natural                   |
| cot         | cot.jsonl (teacher traces), lm 0.1    | as sft-natural + the (tied) token embedding | as sft-natural              |

Curriculum weights w(g) act through the sampler (Stage 3 draws windows with the 1:1.5:2:3
ratio and the 15% long-occlusion quota); the loss weight per sample stays 1 so the weight is
not applied twice.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from cosfly_policy.models.cosfly_vla.configuration import CosFlyVLAConfig

STAGES = ("cpt", "sft-warmup", "sft-natural", "sft-hard", "cot")
# The OpenVLA-style baseline is not part of `all`: one stage from the same CPT backbone.
BASELINE_STAGES = ("openvla-style",)
PREVIOUS = {"sft-warmup": "cpt", "sft-natural": "sft-warmup", "sft-hard": "sft-natural",
            "cot": "sft-hard", "openvla-style": "cpt"}  # fmt: skip


@dataclass
class DataConfig:
    """``cosfly-train data``: expert rollouts -> trajectories, samples, statistics."""

    suite: str = "train"  # a suite name or a suite JSON file (cosfly_sim.suites.load_suite)
    episodes: int = 48  # N evenly spaced episodes of the suite (0: all); with 48,
    # `cosfly-train all` took 47 min on a 2-core machine (docs/model-card.md)
    planned_frames: int = 0  # override the episodes' length (0: keep)
    workers: int = 2  # rollout processes, one TrackingEnv each
    data_dir: str = "data"
    seed_offset: int = 0
    max_bad: int = 5
    cot_easy_every: int = 10
    cpt_every: int = 1


@dataclass
class StageConfig:
    """Fields shared by every training stage (each stage class sets its own defaults)."""

    data_dir: str = "data"
    out_dir: str = "runs/train"
    init: str = ""  # checkpoint to start from ("" = the previous stage's under out_dir)
    model: str = "default"  # "default" | "tiny" | "paper" (CosFlyVLAConfig presets)
    backbone: str = "tinyvl"  # "tinyvl" | "qwen3_5"
    qwen_path: str = ""  # local Qwen3.5 weights folder (backbone qwen3_5)
    steps: int = 200
    batch_size: int = 16  # global batch, split over the data-parallel ranks
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup_steps: int = 20
    grad_clip: float = 1.0
    seed: int = 0
    top_blocks: int = 2  # TinyVL blocks trained from sft-natural on
    lambda_lm: float = 0.0
    strict_data: bool = False  # True: the first bad sample is an error, not a skip
    max_bad_fraction: float = 0.05  # more skipped samples than this fails the stage
    predicted_history_p: float = 0.0  # share of track samples given the tracker's
    # predicted-history form (previous answer repeated; DESIGN.md section 8), 0 = truth only
    ckpt_every: int = 50
    device: str = "cpu"


# Step counts of the shipped default: 1,050 steps x 16 = 17k samples; with the data, ~47 min
# of a 2-core machine (docs/model-card.md). Twice the SFT steps with every block adapted
# flew worse in closed loop (the model card's "what we tried").


@dataclass
class CPTConfig(StageConfig):
    steps: int = 150
    lr: float = 1e-3


@dataclass
class WarmupConfig(StageConfig):
    steps: int = 150
    lr: float = 2e-3


@dataclass
class NaturalConfig(StageConfig):
    steps: int = 350
    lr: float = 5e-4


@dataclass
class HardConfig(StageConfig):
    steps: int = 300
    lr: float = 3e-4
    predicted_history_p: float = 0.2  # robust under history_source:=predicted too
    long_occ_quota: float = 0.15
    weights: dict[str, float] = field(default_factory=lambda: {
        "cruise": 1.0, "turn": 1.5, "avoid_loose": 2.0, "avoid_tight": 3.0,
        "sharp_turn": 2.0, "short_occ": 1.5, "small_alt": 1.0,
    })  # fmt: skip


@dataclass
class CoTConfig(StageConfig):
    steps: int = 100
    lr: float = 2e-4
    lambda_lm: float = 0.1
    predicted_history_p: float = 0.2


@dataclass
class OpenVLAStyleStageConfig(HardConfig):
    """The OpenVLA-style baseline (policies/openvla_style.py) in one stage: from the CPT
    backbone, its token decoder, connectors, heads, queries and the top blocks train on the
    natural + miner windows with the Stage-3 curriculum sampler (the steps of sft-hard)."""

    steps: int = 300
    lr: float = 1e-3


STAGE_CONFIGS: dict[str, type[StageConfig]] = {
    "cpt": CPTConfig, "sft-warmup": WarmupConfig, "sft-natural": NaturalConfig,
    "sft-hard": HardConfig, "cot": CoTConfig, "openvla-style": OpenVLAStyleStageConfig,
}  # fmt: skip


def model_config(cfg: StageConfig) -> CosFlyVLAConfig:
    presets = {"default": CosFlyVLAConfig, "tiny": CosFlyVLAConfig.tiny,
               "paper": CosFlyVLAConfig.paper}  # fmt: skip
    if cfg.model not in presets:
        raise ValueError(f"model: unknown preset {cfg.model!r}; known: {', '.join(presets)}")
    config = presets[cfg.model]()
    config.backbone.kind = cfg.backbone
    if cfg.backbone == "qwen3_5":
        if not cfg.qwen_path:
            raise ValueError("qwen_path: the qwen3_5 backbone needs a local weights folder")
        config.backbone.qwen.model_path = cfg.qwen_path
    config.loss.lm = cfg.lambda_lm
    return config


def vla_config(model) -> CosFlyVLAConfig:
    """The CosFly-VLA config of a CosFly-VLA or OpenVLA-style model (the latter wraps one)."""
    return getattr(model.config, "vla", model.config)


def set_trainable(model, stage: str, cfg: StageConfig) -> list[str]:
    """Freeze everything, then unfreeze what ``stage`` trains (module docstring); returns
    the trainable parameter names."""
    config = vla_config(model)
    qwen = config.backbone.kind == "qwen3_5"
    backbone = model.backbone
    adapted = ("sft-natural", "sft-hard", "cot", "openvla-style")
    if qwen:
        backbone.set_lora_enabled(stage in adapted)
    for p in model.parameters():
        p.requires_grad_(False)
    heads = ("connectors.", "action_expert.", "decoder.", "box_head.", "vis_head.")
    queries = ("backbone.query_embed", "backbone.added_embed") if qwen else ("backbone.queries",)
    chosen = []
    for name, p in model.named_parameters():
        train = False
        if stage == "cpt":
            # The meta-query slots come after the answer tokens, so the LM loss cannot
            # reach them (and DDP insists every trainable parameter gets a gradient).
            train = name.startswith("backbone.") and "lora_" not in name
            train = train and not name.startswith(("backbone.queries", "backbone.query_embed"))
        else:
            train = name.startswith(heads) or name.startswith(queries)
            if stage in adapted:
                if qwen:
                    train = train or "lora_" in name
                else:
                    n = config.backbone.tinyvl.num_layers
                    top = tuple(
                        f"backbone.blocks.{i}." for i in range(max(0, n - cfg.top_blocks), n)
                    )
                    train = train or name.startswith(top) or name.startswith("backbone.norm.")
                    if stage == "cot":
                        train = train or name.startswith("backbone.tok_emb.")
        if train:
            p.requires_grad_(True)
            chosen.append(name)
    return chosen


def config_to_dict(cfg: Any) -> dict:
    return dataclasses.asdict(cfg)
