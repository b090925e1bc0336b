"""``cosfly-train expert-fit``: the action expert trained alone on a frozen backbone.

A full DAgger fit spends most of each step in the backbone, and 1,600 such steps did not
learn the residual's sideways move (docs/model-card.md v20). Here every cached decision
goes through the checkpoint's frozen backbone once; the encoded spans z_act (and the
direct features of an expert with ``direct_pool``) are kept, and only the action expert is
trained on them, for many passes, at the served point (``mean_anchor``) as the rounds'
fit does. Whole episodes can be held out (``held_out_every``); the report gives the served
answer's first-step fit on both parts (``fit_report``). The output is a checkpoint with the
trained expert and every other weight of the init.

``--head tokens`` trains the OpenVLA-style token decoder (policies/openvla_style.py) in the
expert's place instead: the same init's backbone, connectors and heads, the same encoded
decisions, direct features, batches and step budget, so it is the fair baseline of an
expert-fit product (issue 12); it writes an ``openvla-style`` checkpoint, served greedily
at full scale as every token-head baseline is.

    cosfly-train expert-fit --init runs/ship/rounds/round-2/checkpoint \\
        --cache runs/ship/rounds --direct-pool 10 --out runs/ship/expert
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import pickle
import re
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from cosfly_policy.models.cosfly_vla.checkpoint import load_checkpoint, save_checkpoint
from cosfly_policy.models.cosfly_vla.losses import flow_matching_loss
from cosfly_policy.models.cosfly_vla.modeling import CosFlyVLA
from cosfly_policy.training.dagger import (
    SampleCache,
    anchored_flow,
    carry_over,
    check_mean_anchor,
    parse_bool,
    scaled_normaliser,
    token_head_over,
)

log = logging.getLogger("cosfly.expert_fit")

AXES = ("forward", "left", "up", "yaw")


@dataclass
class ExpertFitConfig:
    init: str = ""  # checkpoint whose backbone, connectors and heads are kept (required)
    cache: str = ""  # DAgger run folder(s), comma-separated (required)
    direct_pool: int = -1  # the expert's direct path: -1 the init's, 0 off, N px blocks
    scene_inputs: bool = False  # add the scene readings to the direct path (v23)
    grey_jitter: float = 0.0  # per-decision contrast and brightness jitter of the pooled frame
    steps: int = 2000
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.01
    mean_anchor: float = 1.0  # share of each batch at the served point x0 = 0, t = 0
    # The Euler steps from x0 = 0 the checkpoint is served (and scored) with: 1 answers
    # the velocity at the point the anchor trains; more steps also read the field at t > 0.
    flow_steps: int = 1
    label_scale: float = 0.0  # 0: the init's metadata label_scale
    held_out_every: int = 0  # hold out the episodes whose number is 0 modulo this (0: none)
    train_fraction: float = 1.0  # train on this share of the other episodes
    seed: int = 0
    side_m: float = 2.0  # a label moves sideways when its first step does by more
    # flow: CosFly-VLA's action expert; tokens: the OpenVLA-style token decoder in its place
    # (the fair baseline; mean_anchor, flow_steps and label_scale do not apply to it).
    head: str = "flow"


# --- fit report ----------------------------------------------------------------------------
def r2(y: np.ndarray, p: np.ndarray) -> float:
    """Coefficient of determination of predictions p for labels y (nan for constant y)."""
    var = float(np.var(y))
    return 1.0 - float(np.mean((y - p) ** 2)) / var if var > 0 else float("nan")


def fit_report(pred: np.ndarray, label: np.ndarray, scales: np.ndarray, side_m: float) -> dict:
    """pred, label: (N, 4) first-step residuals in model units; scales (4,) to metres
    (degrees for yaw). Per axis the label's and the prediction's spread and R^2; where the
    label moves sideways by more than ``side_m``, how often the prediction moves that way."""
    report = {}
    for k, axis in enumerate(AXES):
        y, p = label[:, k], pred[:, k]
        report[axis] = {
            "label_std": float(np.std(y) * scales[k]),
            "pred_std": float(np.std(p) * scales[k]),
            "r2": r2(y, p),
        }
    lateral_m = label[:, 1] * scales[1]
    sideways = np.abs(lateral_m) > side_m
    same = np.sign(pred[sideways, 1]) == np.sign(label[sideways, 1])
    report["sideways_labels"] = int(sideways.sum())
    report["same_side"] = float(same.mean()) if sideways.any() else float("nan")
    return report


# --- data ----------------------------------------------------------------------------------
def episode_of(shard: Path) -> tuple[str, int]:
    """The episode a shard was flown on and its number
    (``shard-007-train-sides-0013`` -> ("train-sides-0013", 13))."""
    episode = re.sub(r"^shard-\d+-", "", shard.name)
    match = re.search(r"(\d+)$", episode)
    return episode, int(match.group(1)) if match else -1


def shard_episodes(cache: SampleCache) -> tuple[np.ndarray, np.ndarray]:
    """Per cached decision (in the cache's order), its episode id and number."""
    ids, numbers = [], []
    for path, (arrays, _) in zip(cache.paths, cache.shards, strict=True):
        episode, number = episode_of(path)
        ids += [episode] * len(arrays["chunk"])
        numbers += [number] * len(arrays["chunk"])
    return np.asarray(ids), np.asarray(numbers)


def encode_cache(model: CosFlyVLA, cache: SampleCache, batch: int = 32) -> dict[str, torch.Tensor]:
    """Every cached decision through the frozen backbone: "z_act" (N, M_a, D), "direct"
    (N, F) when the expert has that path, "chunk" (N, H_a, A) the labels as cached."""
    spans, direct, chunks = [], [], []
    model.eval()
    t0 = time.monotonic()
    with torch.no_grad():
        for start in range(0, len(cache), batch):
            inputs, targets = cache.batch(list(range(start, min(start + batch, len(cache)))))
            binputs = model.backbone_inputs(inputs)
            z, _ = model.encode(binputs)
            spans.append(z["act"])
            chunks.append(targets.chunk)
            features = model.direct_inputs(binputs)
            if features is not None:
                direct.append(features)
            done = min(start + batch, len(cache))
            if done % (batch * 20) == 0 or done == len(cache):
                log.info("encoded %d/%d decisions (%.0f s)", done, len(cache),
                         time.monotonic() - t0)  # fmt: skip
    out = {"z_act": torch.cat(spans), "chunk": torch.cat(chunks)}
    if direct:
        out["direct"] = torch.cat(direct)
    return out


# --- training ------------------------------------------------------------------------------
def prepare_model(cfg: ExpertFitConfig) -> CosFlyVLA:
    """The init with the requested direct path (carried over at zero if it had none) and
    the normaliser of its label scale."""
    model = load_checkpoint(cfg.init)
    metadata = dict(model.metadata)
    pool = model.config.action_expert.direct_pool if cfg.direct_pool < 0 else cfg.direct_pool
    scene = cfg.scene_inputs or model.config.processing.scene_inputs
    if scene and pool <= 0:
        raise ValueError("scene inputs go through the direct path: set --direct-pool")
    if (pool, scene) != (
        model.config.action_expert.direct_pool,
        model.config.processing.scene_inputs,
    ):
        config = type(model.config).from_dict(model.config.to_dict())
        config.action_expert.direct_pool = pool
        config.processing.scene_inputs = scene
        model = carry_over(model, config)
    model.metadata = {**metadata, "flow_source": "mean", "flow_steps": cfg.flow_steps}
    model.normaliser = scaled_normaliser(model.config, label_scale(cfg, metadata))
    return model.eval()


def vla_config(model):
    """The CosFlyVLAConfig of a CosFlyVLA model, or the one an OpenVLAStyle model wraps."""
    return getattr(model.config, "vla", model.config)


def direct_pool(model) -> int:
    """The direct path's pool of a CosFlyVLA or OpenVLAStyle model (0: none)."""
    return vla_config(model).action_expert.direct_pool


def label_scale(cfg: ExpertFitConfig, metadata: dict) -> float:
    return cfg.label_scale or float(metadata.get("label_scale", 1.0))


def fit_head(
    head: torch.nn.Module,
    batch_loss: Callable[[torch.Tensor, torch.Generator], torch.Tensor],
    rows: torch.Tensor,
    cfg: ExpertFitConfig,
) -> list[float]:
    """``cfg.steps`` AdamW steps (cosine learning rate) of ``head`` alone, each on a batch of
    the encoded decisions ``rows`` drawn with the seeded generator that ``batch_loss(pick,
    generator)`` also draws its noise from. Returns the per-step losses."""
    opt = torch.optim.AdamW(head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    losses: list[float] = []
    head.train()
    t0 = time.monotonic()
    for step in range(cfg.steps):
        for group in opt.param_groups:
            group["lr"] = cfg.lr * 0.5 * (1 + math.cos(math.pi * step / cfg.steps))
        pick = rows[torch.randint(len(rows), (cfg.batch_size,), generator=gen)]
        loss = batch_loss(pick, gen)
        if not torch.isfinite(loss):
            log.warning("step %d: non-finite loss, batch skipped", step)
            continue
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(head.parameters(), 1.0)
        opt.step()
        losses.append(loss.item())
        if (step + 1) % 250 == 0:
            log.info("step %d/%d loss %.4f (%.0f s)", step + 1, cfg.steps,
                     float(np.mean(losses[-250:])), time.monotonic() - t0)  # fmt: skip
    head.eval()
    return losses


def pooled_width(model) -> int:
    """How many leading direct features are the pooled grey frame (action_expert.py)."""
    config = vla_config(model)
    pool, (h, w) = config.action_expert.direct_pool, config.processing.frame_size
    return (h // pool) * (w // pool) if pool > 0 else 0


def direct_batch(
    direct: torch.Tensor | None, pick: torch.Tensor, jitter: float, width: int, gen
) -> torch.Tensor | None:
    """The direct features of the decisions ``pick``; with ``jitter`` > 0 the pooled frame
    (its first ``width`` columns, in [-1, 1]) of each is scaled by U(1 - j, 1 + j) and
    shifted by U(-j, j), so that the fit reads its pattern rather than its brightness (v23:
    the unseen families' palettes are not downtown's)."""
    if direct is None or jitter <= 0 or width <= 0:
        return None if direct is None else direct[pick]
    rows = direct[pick]
    gain = 1.0 + jitter * (2.0 * torch.rand(len(pick), 1, generator=gen) - 1.0)
    shift = jitter * (2.0 * torch.rand(len(pick), 1, generator=gen) - 1.0)
    return torch.cat([rows[:, :width] * gain + shift, rows[:, width:]], 1)


def train_expert(
    model: CosFlyVLA, data: dict[str, torch.Tensor], rows: torch.Tensor, cfg: ExpertFitConfig
) -> list[float]:
    """The action expert alone on the encoded decisions ``rows`` (``fit_head``); the labels
    are the cached chunks times the label scale."""
    expert = model.action_expert
    scale = label_scale(cfg, model.metadata)
    direct, width = data.get("direct"), pooled_width(model)

    def batch_loss(pick: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        x1 = data["chunk"][pick] * scale
        features = direct_batch(direct, pick, cfg.grey_jitter, width, gen)
        cond = expert.condition(data["z_act"][pick], features)
        velocity = partial(expert.velocity, condition=cond)
        loss = flow_matching_loss(velocity, x1, gen, **anchored_flow(cfg.mean_anchor, x1, gen))
        return loss.mean()

    return fit_head(expert, batch_loss, rows, cfg)


def train_tokens(
    model, data: dict[str, torch.Tensor], rows: torch.Tensor, cfg: ExpertFitConfig
) -> list[float]:
    """An OpenVLAStyle model's token decoder alone (``fit_head``): cross-entropy on the
    256-bin tokens of the cached (unscaled) chunks."""
    direct, width = data.get("direct"), pooled_width(model)

    def batch_loss(pick: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        tokens = model.tokenizer.to_bins(data["chunk"][pick]).flatten(1)
        features = direct_batch(direct, pick, cfg.grey_jitter, width, gen)
        logits = model.decoder.teacher_forced_logits(data["z_act"][pick], tokens, features)
        return F.cross_entropy(logits.transpose(1, 2), tokens)

    return fit_head(model.decoder, batch_loss, rows, cfg)


def served_tokens_first_step(model, data: dict[str, torch.Tensor], batch: int = 256):
    """(N, A) the first waypoint of each encoded decision's greedy token chunk."""
    direct = data.get("direct")
    out = []
    for k in range(0, len(data["z_act"]), batch):
        features = None if direct is None else direct[k : k + batch]
        tokens = model.decoder.greedy(data["z_act"][k : k + batch], features)
        out.append(model.tokenizer.from_bins(tokens).view(len(tokens), -1, 4)[:, 0])
    return torch.cat(out).numpy()


def served_first_step(model: CosFlyVLA, data: dict[str, torch.Tensor], batch: int = 256):
    """(N, A) the first waypoint of each encoded decision's chunk as the checkpoint serves
    it: its own flow steps from x0 = 0."""
    expert = model.action_expert
    steps = int(model.metadata.get("flow_steps", expert.cfg.flow_steps))
    direct = data.get("direct")
    out = []
    for k in range(0, len(data["z_act"]), batch):  # ActionExpert.sample runs without grad
        z_act = data["z_act"][k : k + batch]
        x0 = model.flow_start(len(z_act), "mean")
        features = None if direct is None else direct[k : k + batch]
        out.append(expert.sample(z_act, steps, x0=x0, direct=features)[:, 0])
    return torch.cat(out).numpy()


def split_rows(cfg: ExpertFitConfig, ids: np.ndarray, numbers: np.ndarray):
    """(train rows, held-out mask): whole episodes held out by number, and a seeded share
    of the others kept for training."""
    every = cfg.held_out_every
    held = numbers % every == 0 if every > 0 else np.zeros(len(numbers), bool)
    others = np.unique(ids[~held])
    if len(others) == 0:
        raise ValueError("no episodes left to train on: --held-out-every holds out every one")
    kept = np.random.default_rng(cfg.seed).permutation(others)
    kept = kept[: max(1, round(cfg.train_fraction * len(others)))]
    return torch.from_numpy(np.flatnonzero(~held & np.isin(ids, kept))), held


def run(
    cfg: ExpertFitConfig, out: Path, encoded: Path | None = None, served: dict | None = None
) -> dict:
    """Encode (or reuse ``encoded``), train, report, save the checkpoint to ``out`` (with
    ``served`` metadata, e.g. its residual_scale) and then its report, expert_fit.json."""
    if not cfg.init or not cfg.cache:
        raise ValueError("expert-fit needs --init and --cache")
    if cfg.head not in ("flow", "tokens"):
        raise ValueError(f"head: expected 'flow' or 'tokens', got {cfg.head!r}")
    if cfg.head == "tokens" and served:
        raise ValueError("head tokens: the token head is served greedily at full scale; "
                         "drop --serve-residual-scale")  # fmt: skip
    check_mean_anchor(cfg.mean_anchor)
    if cfg.steps < 1 or cfg.flow_steps < 1:
        raise ValueError(f"steps and flow_steps: at least 1, got {cfg.steps}, {cfg.flow_steps}")
    model = prepare_model(cfg)
    roots = [Path(c) for c in cfg.cache.split(",") if c]
    cache = SampleCache(roots, scene_inputs=model.config.processing.scene_inputs)
    if len(cache) == 0:
        raise ValueError(f"no cached decisions under {cfg.cache}")
    ids, numbers = shard_episodes(cache)
    rows, held = split_rows(cfg, ids, numbers)
    t0 = time.monotonic()
    data = None
    if encoded is not None and encoded.exists():
        try:
            data = torch.load(encoded, weights_only=True)
            length = len(data["chunk"])
        except (OSError, RuntimeError, KeyError, TypeError, pickle.UnpicklingError) as exc:
            raise ValueError(f"{encoded}: not an encoded cache ({exc}); delete it") from exc
        width = model.action_expert.direct[0].in_features if model.action_expert.direct else 0
        got = data["direct"].shape[1] if "direct" in data else 0
        if length != len(cache) or got != width:
            raise ValueError(f"{encoded}: encoded for another cache or direct path "
                             f"({length} decisions, {got} direct features; this fit: "
                             f"{len(cache)}, {width})")  # fmt: skip
    if data is None:
        data = encode_cache(model, cache)
        if encoded is not None:
            torch.save(data, encoded)
    encode_s = time.monotonic() - t0
    t1 = time.monotonic()
    first = data["chunk"][:, 0].numpy()
    if cfg.head == "tokens":
        model, metadata = token_head_over(model), model.metadata
        model.metadata = dict(metadata)
        losses = train_tokens(model, data, rows, cfg)
        pred = served_tokens_first_step(model, data)
        scale = 1.0  # the bins cover the unscaled range
    else:
        losses = train_expert(model, data, rows, cfg)
        pred = served_first_step(model, data)
        scale = label_scale(cfg, model.metadata)
    train_s = time.monotonic() - t1
    first = first * scale
    scales = np.asarray(model.normaliser.scales, np.float64)
    train = rows.numpy()
    report = {
        **asdict(cfg),
        "direct_pool": direct_pool(model),
        "label_scale": scale,
        "decisions": int(len(first)), "train_decisions": int(len(train)),
        "held_out_decisions": int(held.sum()),
        "encode_s": round(encode_s, 1), "train_s": round(train_s, 1),
        "final_loss": float(np.mean(losses[-200:])) if losses else float("nan"),
        "in_sample": fit_report(pred[train], first[train], scales, cfg.side_m),
    }  # fmt: skip
    if held.any():
        report["held_out"] = fit_report(pred[held], first[held], scales, cfg.side_m)
    metadata = {**model.metadata, "stage": "expert-fit", "expert_fit": {
        k: report[k] for k in ("init", "cache", "head", "direct_pool", "steps", "batch_size",
                               "lr", "mean_anchor", "flow_steps", "train_decisions",
                               "train_s")},
        **(served or {})}  # fmt: skip
    if cfg.head == "tokens":
        from cosfly_policy.policies.openvla_style import save_openvla_checkpoint

        metadata["label_scale"] = 1.0
        save_openvla_checkpoint(model, out, metadata)
    else:
        save_checkpoint(model, out, metadata)
    (out / "expert_fit.json").write_text(json.dumps(report, indent=1))
    return report


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cosfly-train expert-fit",
        description="Train the action expert alone on a frozen backbone's encoding of a "
        "DAgger cache, and save the checkpoint with it (module docstring).",
    )
    p.add_argument("--out", required=True, help="checkpoint folder to write")
    p.add_argument("--encoded", default="",
                   help="keep the encoded cache in this file and reuse it when it exists")  # fmt: skip
    p.add_argument("--serve-residual-scale", type=float, default=None,
                   help="the residual_scale the checkpoint is served with (metadata)")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    for name, value in asdict(ExpertFitConfig()).items():
        kind = parse_bool if isinstance(value, bool) else type(value)
        p.add_argument(f"--{name.replace('_', '-')}", type=kind, default=value,
                       help=f"{OPTION_HELP[name]} (default: {value!r})")  # fmt: skip
    return p


OPTION_HELP = {
    "init": "checkpoint whose backbone, connectors and heads are kept (required)",
    "cache": "DAgger run folder(s) whose decisions it trains on, comma-separated (required)",
    "direct_pool": "the expert's direct path: -1 the init's, 0 off, N the px block it pools "
    "the newest frame over",
    "grey_jitter": "j > 0: in training, each decision's pooled frame (direct path) scaled by "
    "U(1-j, 1+j) and shifted by U(-j, j)",
    "scene_inputs": "true: the direct path also reads the scene readings (the road side and "
    "the block-side skyline off the newest frame; processing.scene_inputs)",
    "steps": "training steps",
    "batch_size": "decisions per step",
    "lr": "peak learning rate (cosine to 0)",
    "weight_decay": "AdamW weight decay",
    "mean_anchor": "share of each batch trained at the served point x0 = 0, t = 0",
    "flow_steps": "Euler steps from x0 = 0 the checkpoint is served and scored with",
    "label_scale": "label multiplier; 0 the init's metadata label_scale",
    "held_out_every": "hold out the episodes whose number is 0 modulo this (0: none)",
    "train_fraction": "train on this share of the other episodes (a learning curve)",
    "seed": "seed of the batches, the flow noise and the train_fraction draw",
    "side_m": "a label moves sideways when its first step does by more than this (m)",
    "head": "flow (CosFly-VLA's action expert) or tokens (the OpenVLA-style token decoder "
    "in its place, on the same inputs: the fair baseline; an openvla-style checkpoint)",
}


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    args = vars(build_parser().parse_args(argv))
    out, encoded = Path(args.pop("out")), args.pop("encoded")
    serve_scale, as_json = args.pop("serve_residual_scale"), args.pop("json")
    served = {} if serve_scale is None else {"residual_scale": serve_scale}
    try:
        report = run(ExpertFitConfig(**args), out, Path(encoded) if encoded else None, served)
    except ValueError as exc:
        print(f"cosfly-train expert-fit: error: {exc}", file=sys.stderr)
        return 2
    if as_json:
        print(json.dumps(report, indent=1))
    else:
        for part in ("in_sample", "held_out"):
            if part in report:
                r = report[part]
                fits = "  ".join(f"{a} R^2 {r[a]['r2']:+.2f}" for a in AXES[:3])
                print(f"{part}: {fits}  same side {r['same_side']:.0%} of "
                      f"{r['sideways_labels']} sideways labels")  # fmt: skip
    print(f"checkpoint: {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
