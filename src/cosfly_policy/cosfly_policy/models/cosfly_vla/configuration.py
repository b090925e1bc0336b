"""Dataclass configuration of CosFly-VLA (paper sections 4.2, 4.3 and 5.1).

``CosFlyVLAConfig()`` is the CPU default (TinyVL backbone, a small DiT) that meets the
latency budget of DESIGN.md section 7; ``CosFlyVLAConfig.paper()`` is the paper's head
configuration (12-layer 8-head DiT, 2-layer 8-head transformer connector) on the same
backbone interface. Configs round-trip through plain dicts (``to_dict`` / ``from_dict``)
so checkpoints can store them as JSON and compare them field by field.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from cosfly_sim.limits import ACTION_HORIZON, HISTORY_FRAMES

META_QUERY_KINDS = ("act", "box", "vis")
"""The three prediction families tau, in the order their spans appear in the sequence."""


@dataclass
class TinyVLConfig:
    """The small from-scratch causal vision-language transformer (tinyvl.py)."""

    hidden_size: int = 192
    num_layers: int = 4
    num_heads: int = 6
    mlp_ratio: float = 3.0
    dropout: float = 0.0
    frame_patch: tuple[int, int] = (15, 20)  # (h, w) px on the downscaled frame -> 6 x 8 grid
    crop_patch: int = 12  # px on the full-resolution crop -> 8 x 8 grid for a 96 px crop
    max_prompt_tokens: int = 48
    max_think_tokens: int = 96
    max_positions: int = 512


@dataclass
class QwenBackboneConfig:
    """Qwen3.5 through transformers, local weights only (implemented in qwen_backbone.py).

    ``lora_targets`` name the projection modules that get LoRA; in the hybrid Qwen3.5 only
    the full-attention layers have q/k/v/o projections (see qwen_backbone.py)."""

    model_path: str = ""
    lora_r: int = 16
    lora_alpha: int = 32
    lora_dropout: float = 0.05
    lora_targets: tuple[str, ...] = ("q_proj", "k_proj", "v_proj", "o_proj")
    torch_dtype: str = "float32"


@dataclass
class BackboneConfig:
    kind: str = "tinyvl"  # "tinyvl" | "qwen3_5"
    tinyvl: TinyVLConfig = field(default_factory=TinyVLConfig)
    qwen: QwenBackboneConfig = field(default_factory=QwenBackboneConfig)


@dataclass
class ProcessingConfig:
    """Wire -> model conversion (processing.py). Frame sizes are (height, width) in px."""

    frames: int = HISTORY_FRAMES
    frame_size: tuple[int, int] = (90, 160)  # 640x360 downscaled 4x by area averaging
    crop_size: int = 96  # full-resolution square crop of the current frame around the last box
    # Egocentric: state rows and the action chunk in the UAV's current heading frame
    # (processing.py converts; the wire stays map-frame ENU). False: map-frame (v1).
    egocentric: bool = False
    # Target features: the back-projected target (position and velocity relative to the
    # UAV, seconds since seen) as extra columns of the current state row.
    target_features: bool = False
    # Action prior: "pursuit" makes the flow expert predict a residual over the trail
    # pursuit chunk (policies/pursuit.py); "none" predicts the chunk itself.
    prior: str = "none"
    # Scene inputs: the road side and the block-side skyline read off the newest frame
    # (policies/scene_cues.scene_reading) as extra direct features of the action expert
    # (needs action_expert.direct_pool > 0; v23 tried them as what tells the open side on
    # families the model never trained on: a better held-out fit, no closed-loop gain).
    scene_inputs: bool = False


@dataclass
class MetaQueryConfig:
    num_act: int = 16
    num_box: int = 16
    num_vis: int = 1

    def count(self, kind: str) -> int:
        return {"act": self.num_act, "box": self.num_box, "vis": self.num_vis}[kind]


@dataclass
class ConnectorConfig:
    kind: str = "mlp"  # "mlp": RMSNorm, Linear-GELU-Linear; "transformer": that + 2-layer encoder
    out_size: int = 128
    num_layers: int = 2  # transformer kind only
    num_heads: int = 8  # transformer kind only


@dataclass
class ActionExpertConfig:
    """DiT rectified-flow action expert (action_expert.py)."""

    hidden_size: int = 128
    depth: int = 3
    num_heads: int = 4
    mlp_ratio: float = 2.0
    horizon: int = ACTION_HORIZON
    action_dim: int = 4
    flow_steps: int = 8
    # 0: the expert is conditioned on the z_act span alone. N > 0: its global condition
    # also reads the newest frame in grey, mean-pooled over N x N px blocks, and the state
    # rows, through a zero-initialised MLP (v21: a linear probe reads the open side off
    # these inputs better than off the span; action_expert.direct_features).
    direct_pool: int = 0


@dataclass
class HeadConfig:
    hidden_size: int = 128
    # Where the box head places the box centre: "image", anywhere in the frame (v1-v6), or
    # "crop", relative to the full-resolution crop around the last known box (heads.py).
    box_frame: str = "image"


@dataclass
class ActionScales:
    """Per-dimension normalisation scales in model units (m, m, m, degrees): one decision
    step's bounds (5 m, 5 m, 2 m, 30 deg), see cosfly_sim.limits.UavLimits."""

    dx: float = 5.0
    dy: float = 5.0
    dz: float = 2.0
    dyaw_deg: float = 30.0

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.dx, self.dy, self.dz, self.dyaw_deg)


@dataclass
class LossWeights:
    """(lambda_a, lambda_b, lambda_v, lambda_lm) of eq. (loss); the CoT stage sets lm=0.1."""

    act: float = 1.0
    box: float = 1.0
    vis: float = 0.05
    lm: float = 0.0
    # Inside L_box = box_l1 * L1 + giou * (1 - GIoU). The paper gives no weights (1, 1);
    # GIoU's gradient is weak once a predicted box contains a ~8x20 px target, and DETR's
    # (5, 2) trains such targets faster (see the report / docs).
    box_l1: float = 1.0
    giou: float = 1.0


@dataclass
class CosFlyVLAConfig:
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    processing: ProcessingConfig = field(default_factory=ProcessingConfig)
    queries: MetaQueryConfig = field(default_factory=MetaQueryConfig)
    connector: ConnectorConfig = field(default_factory=ConnectorConfig)
    action_expert: ActionExpertConfig = field(default_factory=ActionExpertConfig)
    heads: HeadConfig = field(default_factory=HeadConfig)
    scales: ActionScales = field(default_factory=ActionScales)
    loss: LossWeights = field(default_factory=LossWeights)

    @staticmethod
    def paper(backbone_kind: str = "tinyvl") -> CosFlyVLAConfig:
        """The paper's head configuration: 12-layer 8-head DiT, 2-layer 8-head connector."""
        cfg = CosFlyVLAConfig()
        cfg.backbone.kind = backbone_kind
        cfg.connector = ConnectorConfig(kind="transformer", out_size=256, num_layers=2, num_heads=8)
        cfg.action_expert = ActionExpertConfig(hidden_size=256, depth=12, num_heads=8)
        cfg.heads = HeadConfig(hidden_size=256)
        return cfg

    @staticmethod
    def tiny() -> CosFlyVLAConfig:
        """A very small configuration for unit tests."""
        cfg = CosFlyVLAConfig()
        cfg.backbone.tinyvl = TinyVLConfig(
            hidden_size=64,
            num_layers=2,
            num_heads=4,
            mlp_ratio=2.0,
            max_prompt_tokens=32,
            max_think_tokens=24,
        )
        cfg.connector = ConnectorConfig(kind="mlp", out_size=64)
        cfg.action_expert = ActionExpertConfig(hidden_size=64, depth=2, num_heads=4)
        cfg.heads = HeadConfig(hidden_size=64)
        return cfg

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(data: dict[str, Any]) -> CosFlyVLAConfig:
        return _build(CosFlyVLAConfig, data, "")


def _build(cls: type, data: dict[str, Any], prefix: str) -> Any:
    """Rebuild a (nested) dataclass from a dict, rejecting unknown fields by name."""
    if not isinstance(data, dict):
        raise ValueError(f"config field {prefix or '<root>'}: expected an object, got {data!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"unknown config field(s): {', '.join(prefix + u for u in unknown)}")
    kwargs = {}
    for name, value in data.items():
        default = getattr(cls(), name)
        if dataclasses.is_dataclass(default):
            kwargs[name] = _build(type(default), value, f"{prefix}{name}.")
        elif isinstance(default, tuple):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    return cls(**kwargs)


def config_differences(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    """Dotted names of the fields where two config dicts differ, with both values."""
    diffs = []
    for key in sorted(set(a) | set(b)):
        name = prefix + key
        if key not in a or key not in b:
            diffs.append(f"{name}: only in {'first' if key in a else 'second'}")
        elif isinstance(a[key], dict) and isinstance(b[key], dict):
            diffs.extend(config_differences(a[key], b[key], name + "."))
        elif _norm(a[key]) != _norm(b[key]):
            diffs.append(f"{name}: {_norm(a[key])!r} vs {_norm(b[key])!r}")
    return diffs


def _norm(value: Any) -> Any:
    return list(value) if isinstance(value, tuple | list) else value
