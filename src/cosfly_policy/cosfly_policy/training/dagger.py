"""Closed-loop data aggregation (DAgger) with the privileged expert, over a sample cache.

A round: fly the current CosFly-VLA policy on train-split episodes (runner.py), with the
teacher flying a step instead at rate beta_r = beta0 * decay^r; label every visited
decision with the teacher's chunk from that state (``teacher``: the full privileged
expert, or the causal correction of the policy's prior chunk, cosfly_sim/correction.py);
process each decision once into the exact tensors the model consumes (``SampleCache``:
uint8 pixels, memory-mapped, no decoding at train time); then fine-tune on everything
aggregated so far.

The model's action target is what ``processing.chunk_to_model`` makes of the teacher's
chunk: the residual over the pursuit prior, in the heading frame, when the config asks
for them. ``init_from`` turns a v1 checkpoint (map frame, no prior) into the new layout:
every weight that fits is kept, the new state columns start at zero, and the action
expert's output layer is zeroed so that the policy starts exactly as its prior.

Resumable: each finished round writes ``round-R/done.json`` and the checkpoint it
trained; a rerun skips finished rounds and episode shards that are already on disk,
continues a round's (or a retrain's) training from its last ``train-progress.pt`` (every
250 steps), and refuses a different config (``dagger_config.json``).

    cosfly-train dagger --out runs/dagger --rounds 3 --export PATH
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import multiprocessing as mp
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from cosfly_policy.models.cosfly_vla.checkpoint import (
    CheckpointError,
    is_complete,
    load_checkpoint,
    read_checkpoint_config,
    read_checkpoint_doc,
    save_checkpoint,
)
from cosfly_policy.models.cosfly_vla.configuration import CosFlyVLAConfig
from cosfly_policy.models.cosfly_vla.modeling import CosFlyVLA
from cosfly_policy.models.cosfly_vla.processing import (
    ActionNormaliser,
    ModelInputs,
    Targets,
    chunk_to_model,
    make_targets,
    process_window,
)

log = logging.getLogger("cosfly.dagger")

PIXEL_ARRAYS = ("frames", "crop")
FLOAT_ARRAYS = ("crop_box", "state", "chunk", "box", "box_valid", "visible")
# Wire-unit inputs and labels, so that an ablation with another processing config
# (no heading frame, no prior, no target features) retrains on the same decisions.
RAW_ARRAYS = ("raw_poses", "raw_boxes", "raw_visible", "raw_expert", "raw_prior", "raw_target")


@dataclass
class DaggerConfig:
    init_from: str = ""  # checkpoint to start from ("" = the shipped v1 SFT, checkpoints/sft-v1)
    suite: str = "train"
    rounds: int = 2
    episodes_per_round: int = 16
    beta0: float = 0.5  # chance that the expert flies a step in round 0
    beta_decay: float = 0.5
    steps_per_round: int = 600
    batch_size: int = 16
    lr: float = 3e-4
    weight_decay: float = 0.01
    workers: int = 2
    seed: int = 0
    egocentric: bool = True
    target_features: bool = True
    prior: str = "pursuit"
    # Who labels the visited steps (runner.TEACHERS): "expert", the full privileged expert
    # (its own 28 m strategy), "correction", the prior's chunk shifted to where the map's
    # ray tests keep the line of sight (cosfly_sim/correction.py; causal), or "scene", the
    # default pursuit prior reading the frame (not privileged).
    teacher: str = "expert"
    # The student's own prior: PursuitConfig fields as comma-separated FIELD=VALUE over the
    # defaults, flown in the rounds and written into the checkpoints' metadata. With
    # teacher "scene" and "open_streets=false" the flow expert learns the open-street
    # placement from the frames instead of the hand-written cues.
    prior_overrides: str = ""
    # The correction teacher's own settings in the rounds (CorrectionConfig fields as
    # FIELD=VALUE items separated by ';', since tuple values hold commas): who flies the
    # mixed-in steps and labels every decision. A relabel after the rounds (relabel.py)
    # labels the states a default teacher's rounds visited; this flies the teacher it
    # labels with, so the student also visits the states that teacher's moves lead to.
    teacher_overrides: str = ""
    # The residual is small against the flow's unit noise (label std 0.1-0.4 in the 5 m /
    # 5 m / 2 m action scales), and the box loss dominates the shared, clipped gradient: an
    # overfit test on 70 decisions fit dz with R^2 0.16 as trained, 0.99 with labels x4 and
    # the action loss alone (docs/model-card.md). label_scale multiplies the model-space
    # action labels (the checkpoint's normaliser divides its scales by it, so the policy
    # decodes what it learnt); action_loss_only trains without the box and visibility terms.
    label_scale: float = 1.0
    action_loss_only: bool = False
    # The policy is served at one Euler step from x0 = 0, i.e. the velocity at (x = 0, t = 0),
    # which the flow loss at uniform t and unit noise trains only in passing: a fit on 1,680
    # wide-teacher decisions answered the lateral label (std 1.8 m) with std 0.06 m (R^2
    # 0.01; docs/model-card.md v20). mean_anchor is the share of each batch trained at that
    # point instead (x0 = 0, t = 0: the same flow loss, there a regression of the label on
    # the observation); 0 keeps the paper's objective.
    mean_anchor: float = 0.0
    # The action expert's direct path (ActionExpertConfig.direct_pool): 0 reads the z_act
    # span alone; N > 0 also the newest frame pooled over N x N px blocks and the state
    # rows, which a linear probe reads the open side from better than the span (v21); -1
    # keeps the init's. An init without it carries over with that path at zero.
    direct_pool: int = -1
    # "tokens": the OpenVLA-style baseline's head (256-bin action tokens, policies/
    # openvla_style.py) on this init's backbone, connectors and box / visibility heads, so
    # that a retrain on the same decisions compares the heads alone (retrain only).
    head: str = "flow"
    # "crop": the box head answers relative to the crop around the last known box
    # (models/cosfly_vla/heads.py); the shapes do not change, so any checkpoint can start.
    box_frame: str = "image"
    # The history the rounds' windows carry (runner.HISTORY_MODES): "truth", the paper's
    # protocol, or "predicted", the policy's own last box and visibility, so that the heads
    # train on the drift their own errors cause (the labels are the true box either way).
    history: str = "truth"
    # The rounds render only what the model consumes (runner.parse_view: "160x90" or
    # "320x180", about 4.7x / 2.6x the frames per second; bench/model_view.py), ""
    # the camera's 640x360 frames. The cache stores the same tensors either way.
    view: str = ""
    # The share of the learned residual the rounds fly (a policy with a prior). 1 flies the
    # residual as trained; a checkpoint served at a smaller residual_scale visits other
    # states, which a round flown at that scale aggregates. Round 0 flies the init, whose
    # residual starts at zero unless keep_residual.
    fly_residual_scale: float = 1.0
    # The flow expert's Euler steps the rounds fly; 0: the model config's (8). A checkpoint
    # served with another count (its metadata's flow_steps) visits other states.
    fly_flow_steps: int = 0
    # Start from the init's own residual instead of zero (an init of this run's layout
    # only): a round 0 that flies a trained checkpoint as served, a retrain that goes on.
    keep_residual: bool = False
    # Round r flies block (round_offset + r) of the seeded episode order, so a second run
    # over the same suites and seed (a collection flown by a later fit, expert_fit.py) flies
    # episodes the first did not; its mixing rate still decays from beta0 by r.
    round_offset: int = 0

    def prior_config(self):
        """The student's PursuitConfig (ValueError on a malformed override)."""
        from cosfly_policy.policies.pursuit import PursuitConfig

        return PursuitConfig().with_overrides(
            item for item in self.prior_overrides.split(",") if item.strip()
        )

    def teacher_config(self):
        """The rounds' CorrectionConfig (ValueError naming a malformed override)."""
        from cosfly_sim.correction import CorrectionConfig

        return CorrectionConfig().with_overrides(override_items(self.teacher_overrides))

    def model_config(self, base: CosFlyVLAConfig) -> CosFlyVLAConfig:
        cfg = CosFlyVLAConfig.from_dict(base.to_dict())
        cfg.processing.egocentric = self.egocentric
        cfg.processing.target_features = self.target_features
        cfg.processing.prior = self.prior
        cfg.heads.box_frame = self.box_frame
        if self.direct_pool >= 0:
            cfg.action_expert.direct_pool = self.direct_pool
        return cfg


def override_items(overrides: str | list[str]) -> list[str]:
    """FIELD=VALUE items from a ';'-separated string (a DaggerConfig field) or a list."""
    if isinstance(overrides, str):
        overrides = overrides.split(";")
    return [item.strip() for item in overrides if item.strip()]


# --- the sample cache --------------------------------------------------------------------
def to_cached(inputs: ModelInputs, targets: Targets) -> dict[str, np.ndarray]:
    """One processed sample as the arrays the cache stores (pixels as uint8)."""
    return {
        "frames": _to_uint8(inputs.frames[0]),
        "crop": _to_uint8(inputs.crop[0]),
        "crop_box": inputs.crop_box[0].numpy(),
        "state": inputs.state[0].numpy(),
        "chunk": targets.chunk[0].numpy(),
        "box": targets.box[0].numpy(),
        "box_valid": targets.box_valid.numpy().reshape(()),
        "visible": targets.visible.numpy().reshape(()),
    }


def raw_fields(decision, prior) -> dict[str, np.ndarray]:
    """The wire-unit record of one labelled decision (see RAW_ARRAYS)."""
    w, p = decision.window, prior
    target = np.zeros(6, np.float32)
    if p is not None and p.seen:
        target[:] = (*p.target, *p.velocity, p.hidden_s, 1.0)
    return {
        "raw_poses": np.asarray(w.poses, np.float32),
        "raw_boxes": np.asarray(w.boxes, np.float32),
        "raw_visible": np.asarray(w.visible, np.float32),
        "raw_expert": np.asarray(decision.expert_chunk, np.float32),
        "raw_prior": np.asarray(
            np.zeros_like(decision.expert_chunk) if p is None else p.chunk, np.float32
        ),
        "raw_target": target,
    }


def _to_uint8(x: torch.Tensor) -> np.ndarray:
    return torch.round(x * 255.0).clamp_(0, 255).to(torch.uint8).numpy()


def write_shard(path: Path, samples: list[dict[str, np.ndarray]], prompts: list[str]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.mkdir(parents=True, exist_ok=True)
    for key in (*PIXEL_ARRAYS, *FLOAT_ARRAYS, *RAW_ARRAYS):
        if key in samples[0]:
            np.save(tmp / f"{key}.npy", np.stack([s[key] for s in samples]))
    (tmp / "prompts.json").write_text(json.dumps(prompts))
    tmp.rename(path)  # a shard exists only once complete


class SampleCache:
    """Every shard under ``root`` (``round-*/shard-*``; a list of run folders: all of
    theirs, in that order), memory-mapped.

    ``model_config``: rebuild the state rows and the action target from the shards' wire
    records for this config (an ablation's parameterisation) instead of reading the
    stored ones. ``scene_inputs``: give each batch the scene readings of its newest
    frames (processing.scene_features), computed once per decision from the cached frame
    and wire records; None (default): what ``model_config`` reads, else none."""

    def __init__(
        self,
        root: Path | list[Path],
        model_config: CosFlyVLAConfig | None = None,
        scene_inputs: bool | None = None,
    ) -> None:
        self.model_config = model_config
        if scene_inputs is None:
            scene_inputs = model_config is not None and model_config.processing.scene_inputs
        self.scene_inputs = scene_inputs
        self._scene_rows: dict[tuple[int, int], torch.Tensor] = {}  # training revisits rows
        self.shards, self.paths = [], []  # paths: each shard's folder, in the same order
        roots = root if isinstance(root, list) else [root]
        paths = [path for r in roots for path in sorted(Path(r).glob("round-*/shard-*"))]
        for path in paths:
            if path.name.endswith(".tmp"):
                continue
            try:
                arrays = {k: np.load(path / f"{k}.npy", mmap_mode="r")
                          for k in (*PIXEL_ARRAYS, *FLOAT_ARRAYS)}  # fmt: skip
                for k in RAW_ARRAYS:
                    if (path / f"{k}.npy").exists():
                        arrays[k] = np.load(path / f"{k}.npy", mmap_mode="r")
                    elif model_config is not None:
                        raise ValueError(f"no wire record {k}.npy to rebuild from")
                prompts = json.loads((path / "prompts.json").read_text())
            except (OSError, ValueError) as exc:
                raise ValueError(f"corrupt cache shard {path}: {exc}") from exc
            n = len(prompts)
            bad = [k for k, v in arrays.items() if v.shape[0] != n]
            if bad:
                raise ValueError(f"corrupt cache shard {path}: {bad} disagree with {n} prompts")
            self.shards.append((arrays, prompts))
            self.paths.append(path)
        self.index = [(i, j) for i, (_, p) in enumerate(self.shards) for j in range(len(p))]

    def __len__(self) -> int:
        return len(self.index)

    def batch(self, rows: list[int]) -> tuple[ModelInputs, Targets]:
        picks = [self.index[r] for r in rows]

        def stack(key):
            return torch.from_numpy(np.stack([self.shards[i][0][key][j] for i, j in picks]))

        state, chunk = stack("state").float(), stack("chunk").float()
        if self.model_config is not None:
            state, chunk = self._rebuild(picks)
        inputs = ModelInputs(
            frames=stack("frames").float().mul_(1.0 / 255.0),
            crop=stack("crop").float().mul_(1.0 / 255.0),
            crop_box=stack("crop_box").float(),
            state=state,
            state_text=["" for _ in picks],
            prompt=[self.shards[i][1][j] for i, j in picks],
            scene=self._scene(picks) if self.scene_inputs else None,
        )
        targets = Targets(
            chunk=chunk,
            box=stack("box").float(),
            box_valid=stack("box_valid").float().reshape(-1),
            visible=stack("visible").float().reshape(-1),
            weight=torch.ones(len(picks)),
        )
        return inputs, targets

    def _scene(self, picks) -> torch.Tensor:
        for i, j in picks:
            if (i, j) in self._scene_rows:
                continue
            arrays = self.shards[i][0]
            if "raw_poses" not in arrays:
                raise ValueError(f"cache shard {self.paths[i]}: no wire records for scene inputs")
            self._scene_rows[i, j] = scene_row(arrays, j)
        return torch.cat([self._scene_rows[pick] for pick in picks])

    def _rebuild(self, picks) -> tuple[torch.Tensor, torch.Tensor]:
        from cosfly_policy.models.cosfly_vla.processing import state_features

        cfg = self.model_config
        states, chunks = [], []
        for i, j in picks:
            a = self.shards[i][0]
            window, prior = wire_record(a, j)
            states.append(state_features(window, cfg.scales, cfg.processing, prior))
            chunks.append(chunk_to_model(a["raw_expert"][j], window.poses[-1], cfg.processing,
                                         prior, base_normaliser(cfg)))  # fmt: skip
        return torch.from_numpy(np.stack(states)), torch.stack(chunks).float()


def scene_row(arrays: dict[str, np.ndarray], j: int) -> torch.Tensor:
    """(1, len(SCENE_FEATURES)): sample ``j``'s scene reading (processing.scene_features)
    from its cached newest frame and wire records."""
    from cosfly_policy.models.cosfly_vla.processing import scene_features

    window, prior = wire_record(arrays, j)
    image = np.asarray(arrays["frames"][j, -1]).transpose(1, 2, 0)
    return scene_features(image, window.poses[-1], prior)


def wire_record(arrays: dict[str, np.ndarray], j: int):
    """Sample ``j``'s history window (no pixels) and prior inputs from a shard's wire
    records (RAW_ARRAYS): what a label in model units is computed from."""
    from cosfly_policy.interface import Window
    from cosfly_policy.models.cosfly_vla.processing import PriorInputs

    t = np.asarray(arrays["raw_target"][j], np.float64)
    prior = PriorInputs(np.asarray(arrays["raw_prior"][j], np.float64), t[0:2], t[2:4],
                        float(t[4]), bool(t[5]))  # fmt: skip
    window = Window(frames=np.zeros(0), prompt="", poses=np.asarray(arrays["raw_poses"][j]),
                    boxes=np.asarray(arrays["raw_boxes"][j]),
                    visible=np.asarray(arrays["raw_visible"][j]) > 0.5)  # fmt: skip
    return window, prior


# --- rounds ------------------------------------------------------------------------------
V1_CHECKPOINT = "sft-v1"  # the CPT + SFT + CoT recipe's checkpoint, shipped as DAgger's start


def v1_checkpoint() -> Path:
    from importlib import resources

    return Path(str(resources.files("cosfly_policy"))) / "checkpoints" / V1_CHECKPOINT


def init_model(source: str, cfg: DaggerConfig) -> CosFlyVLA:
    """A checkpoint carried over to the DAgger config (module docstring); one that already
    has this layout (e.g. an earlier DAgger run's) keeps every weight. Either way, with a
    prior the action expert's output layer starts at zero: a run starts from its prior
    (``keep_residual``: from the init's own residual)."""
    old = load_checkpoint(source or v1_checkpoint())
    new_cfg = cfg.model_config(old.config)
    same_layout = (old.config.processing == new_cfg.processing
                   and old.config.action_expert == new_cfg.action_expert)  # fmt: skip
    if cfg.keep_residual:
        name, trained_scale = source or V1_CHECKPOINT, old.metadata.get("label_scale", 1.0)
        if not same_layout:
            raise ValueError(f"keep_residual: {name} has another processing or action "
                             "expert config than this run's, so its residual means something "
                             "else")  # fmt: skip
        if trained_scale != cfg.label_scale:
            raise ValueError(f"keep_residual: {name} was trained with label_scale "
                             f"{trained_scale}, this run has {cfg.label_scale}")  # fmt: skip
    model = old if same_layout else carry_over(old, new_cfg)
    model.config.heads.box_frame = model.box_head.frame = new_cfg.heads.box_frame
    if new_cfg.processing.prior != "none" and not cfg.keep_residual:
        torch.nn.init.zeros_(model.action_expert.out.weight)
        torch.nn.init.zeros_(model.action_expert.out.bias)
    model.normaliser = scaled_normaliser(model.config, cfg.label_scale)
    return model


def scaled_normaliser(config: CosFlyVLAConfig, label_scale: float) -> ActionNormaliser:
    """The action scales divided by ``label_scale`` (the cache stores labels in the
    unscaled ones, ``base_normaliser``)."""
    if not label_scale > 0:
        raise ValueError(f"label_scale must be positive, got {label_scale}")
    return ActionNormaliser(tuple(s / label_scale for s in config.scales.as_tuple()))


def base_normaliser(config: CosFlyVLAConfig) -> ActionNormaliser:
    return ActionNormaliser(config.scales.as_tuple())


def carry_over(old: CosFlyVLA, new_cfg: CosFlyVLAConfig) -> CosFlyVLA:
    """Every weight of ``old`` that fits ``new_cfg``; new input columns (state rows, direct
    features) start at zero."""
    model = CosFlyVLA(new_cfg)
    own = model.state_dict()
    for name, value in old.state_dict().items():
        if name not in own:
            continue
        if own[name].shape == value.shape:
            own[name] = value.clone()
        elif name.endswith(("state_proj.weight", "direct.0.weight")):
            own[name].zero_()
            own[name][:, : value.shape[1]] = value
    model.load_state_dict(own)
    model.normaliser = old.normaliser
    return model


def round_metadata(stage: str, cfg: DaggerConfig, stats: dict) -> dict:
    """A trained checkpoint's metadata: how it is served (the flow mean) and the prior
    geometry and teacher it was flown and labelled with."""
    return {"stage": stage, "flow_source": "mean", "prior_config": asdict(cfg.prior_config()),
            "teacher": cfg.teacher, "teacher_overrides": cfg.teacher_overrides,
            "label_scale": cfg.label_scale, "head": cfg.head,
            "action_loss_only": cfg.action_loss_only, "mean_anchor": cfg.mean_anchor,
            **stats}  # fmt: skip


def collect_episode(args: tuple) -> tuple[str, int, int]:
    """Worker: fly one episode, write its shard. -> (episode_id, samples, holds)."""
    (ckpt, spec_dict, beta, seed, shard, teacher, prior_config, history, view, scale, steps,
     correction) = args  # fmt: skip
    torch.set_num_threads(1)
    from cosfly_sim.episode import EpisodeSpec

    from cosfly_policy.policies.cosfly_vla_policy import CosFlyVLAPolicy
    from cosfly_policy.runner import ClosedLoopRunner, parse_view

    spec = EpisodeSpec.from_dict(spec_dict)
    # The round flies its own residual share and flow steps (fly_residual_scale,
    # fly_flow_steps), whatever a checkpoint serves with, over the run's own prior
    # (prior_overrides), whatever the init recorded.
    policy = CosFlyVLAPolicy(checkpoint=ckpt, flow_source="mean", seed=seed, residual_scale=scale,
                             flow_steps=steps or None, prior_config=prior_config)  # fmt: skip
    runner = ClosedLoopRunner(render=True, history=history, view=parse_view(view),
                              crop_size=policy.config.processing.crop_size,
                              correction=correction)  # fmt: skip
    try:
        run = runner.fly(policy, spec, label=True, expert_prob=beta, teacher=teacher,
                         rng=np.random.default_rng(seed), keep=True)  # fmt: skip
    finally:
        runner.close()
    cfg = policy.config
    samples, prompts = [], []
    for d in run.decisions:
        prior = d.prediction.extra.get("prior")
        if d.expert_chunk is None or "hold" in d.prediction.extra:
            continue
        inputs = process_window(d.window, cfg.processing, cfg.scales, prior)
        targets = make_targets(d.expert_chunk, d.truth_box, d.truth_visible)
        targets.chunk = chunk_to_model(  # the residual / heading-frame form, unscaled units
            d.expert_chunk, d.window.poses[-1], cfg.processing, prior, base_normaliser(cfg)
        ).unsqueeze(0)
        samples.append(to_cached(inputs, targets) | raw_fields(d, prior))
        prompts.append(d.window.prompt)
    if samples:
        write_shard(Path(shard), samples, prompts)
    return spec.episode_id, len(samples), run.holds


def train_round(
    model: CosFlyVLA, cache: SampleCache, cfg: DaggerConfig, r: int, progress: Path | None = None
) -> dict:
    """``cfg.steps_per_round`` steps on the cache. With ``progress``, the weights, optimizer
    and sampler state go there every ``SAVE_EVERY`` steps, and a rerun continues from them
    (the same steps as an uninterrupted run); the caller removes it once the round's
    checkpoint is saved."""
    owner = model.config if isinstance(model, CosFlyVLA) else model.config.vla  # token head
    weights = owner.loss
    if cfg.action_loss_only:
        owner.loss = replace(weights, box=0.0, vis=0.0)
    try:
        return _train_steps(model, cache, cfg, r, progress)
    finally:
        owner.loss = weights


SAVE_EVERY = 250


def _train_steps(
    model: CosFlyVLA, cache: SampleCache, cfg: DaggerConfig, r: int, progress: Path | None
) -> dict:
    gen = torch.Generator().manual_seed(cfg.seed * 1000 + r)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    first, losses, spent = 0, [], 0.0
    if progress is not None and progress.exists():
        first, losses, spent = _resume_steps(progress, model, opt, gen, cfg, r, len(cache))
        log.info("round %d: resuming at step %d/%d from %s", r, first, cfg.steps_per_round,
                 progress)  # fmt: skip
    model.train()
    t0, trained = time.monotonic(), 0  # this process's share, for samples/s
    for step in range(first, cfg.steps_per_round):
        lr = cfg.lr * 0.5 * (1 + math.cos(math.pi * step / cfg.steps_per_round))
        for group in opt.param_groups:
            group["lr"] = lr
        rows = torch.randint(len(cache), (cfg.batch_size,), generator=gen).tolist()
        inputs, targets = cache.batch(rows)
        targets.chunk = targets.chunk * cfg.label_scale
        out = model(
            inputs, targets, generator=gen, **anchored_flow(cfg.mean_anchor, targets.chunk, gen)
        )
        if not torch.isfinite(out.total):
            log.warning("round %d step %d: non-finite loss, batch skipped", r, step)
            continue
        opt.zero_grad(set_to_none=True)
        out.total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        losses, trained = [*losses[-49:], out.as_floats()], trained + 1
        if (step + 1) % 50 == 0:
            last = {k: np.mean([x[k] for x in losses]) for k in losses[-1]}
            rate = trained * cfg.batch_size / (time.monotonic() - t0)
            log.info("round %d step %d/%d act %.4f box %.4f vis %.4f (%.1f samples/s)",
                     r, step + 1, cfg.steps_per_round, last["act"], last["box"], last["vis"],
                     rate)  # fmt: skip
        last_step = step + 1 == cfg.steps_per_round
        if progress is not None and (step + 1) % SAVE_EVERY == 0 and not last_step:
            _save_steps(progress, model, opt, gen, cfg, r, len(cache), step + 1, losses,
                        spent + time.monotonic() - t0)  # fmt: skip
    model.eval()
    tail = losses or [{"act": float("nan"), "box": float("nan"), "vis": float("nan")}]
    own_s = time.monotonic() - t0
    return {k: float(np.mean([x[k] for x in tail])) for k in ("act", "box", "vis")} | {
        "train_s": round(spent + own_s, 1),
        "samples_per_s": round(trained * cfg.batch_size / own_s, 2) if own_s > 0 else 0.0,
    }


def check_mean_anchor(mean_anchor: float) -> None:
    if not 0.0 <= mean_anchor <= 1.0:
        raise ValueError(f"mean_anchor: a share of the batch in [0, 1], got {mean_anchor}")


def anchored_flow(mean_anchor: float, chunk: torch.Tensor, gen: torch.Generator) -> dict:
    """The flow noise x0 and time t of one batch, a ``mean_anchor`` share of its rows at the
    served point (x0 = 0, t = 0); {} without anchoring (the model draws them itself)."""
    if mean_anchor <= 0.0:
        return {}
    x0 = torch.randn(chunk.shape, generator=gen)
    t = torch.rand((chunk.shape[0],), generator=gen)
    at_mean = torch.rand((chunk.shape[0],), generator=gen) < mean_anchor
    x0[at_mean], t[at_mean] = 0.0, 0.0
    return {"x0": x0, "t": t}


def _progress_key(cfg: DaggerConfig, r: int, samples: int) -> str:
    # The worker and round counts change no round's result, so a resume may use others; a
    # field at its default is left out, so that a field added since the file was saved
    # keeps it valid.
    default = asdict(DaggerConfig())
    ignored = ("workers", "rounds")
    fields = {k: v for k, v in asdict(cfg).items() if k not in ignored and v != default[k]}
    return json.dumps({**fields, "round": r, "samples": samples}, sort_keys=True)


def _save_steps(path, model, opt, gen, cfg, r, samples, step, losses, elapsed) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"key": _progress_key(cfg, r, samples), "step": step, "elapsed": elapsed,
                "losses": losses, "model": model.state_dict(), "opt": opt.state_dict(),
                "gen": gen.get_state()}, tmp)  # fmt: skip
    tmp.replace(path)  # a kill mid-write leaves the previous file whole


def _resume_steps(path, model, opt, gen, cfg, r, samples) -> tuple[int, list, float]:
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unreadable file is named, not half-used
        raise ValueError(f"{path}: unreadable training progress ({err}); delete it to restart "
                         "the round") from None  # fmt: skip
    if saved.get("key") != _progress_key(cfg, r, samples):
        raise ValueError(f"{path}: saved by a different config or cache (round {r}, {samples} "
                         "samples); delete it to restart the round")  # fmt: skip
    model.load_state_dict(saved["model"])
    opt.load_state_dict(saved["opt"])
    gen.set_state(saved["gen"])
    return int(saved["step"]), list(saved["losses"]), float(saved["elapsed"])


def token_head_over(model: CosFlyVLA):
    """The OpenVLA-style model on ``model``'s config, with every weight they share
    (backbone, connectors, box and visibility heads) copied; the token decoder is new."""
    from cosfly_policy.policies.openvla_style import OpenVLAStyle, OpenVLAStyleConfig

    tokens = OpenVLAStyle(OpenVLAStyleConfig(vla=CosFlyVLAConfig.from_dict(model.config.to_dict())))
    own = tokens.state_dict()
    shared = {k: v for k, v in model.state_dict().items() if k in own and own[k].shape == v.shape}
    tokens.load_state_dict({**own, **shared})
    return tokens


def is_token_checkpoint(path: str) -> bool:
    """Whether ``path`` holds an OpenVLA-style (token head) checkpoint; anything else goes
    to ``init_model``, whose loader names what is wrong with it."""
    from cosfly_policy.policies.openvla_style import FORMAT

    if not path:
        return False
    try:
        read_checkpoint_doc(path, fmt=FORMAT)
    except CheckpointError:
        return False
    return True


def continue_token_head(cfg: DaggerConfig):
    """A token-head checkpoint trained further: every weight kept, the decoder included,
    so a baseline's budget can be spent in stages as CosFly-VLA's rounds and fit are."""
    from cosfly_policy.policies.openvla_style import load_openvla_checkpoint

    model = load_openvla_checkpoint(cfg.init_from)
    wanted = cfg.model_config(model.config.vla).processing
    if model.config.vla.processing != wanted:
        raise ValueError(f"{cfg.init_from}: its processing differs from this retrain's "
                         f"({model.config.vla.processing} vs {wanted})")  # fmt: skip
    return model


def round_episodes(specs: list, cfg: DaggerConfig, r: int) -> list:
    """The episodes round ``r`` flies: block ``round_offset + r`` of the seeded permutation
    of ``specs``, in suite order; none once the suites have run out (the round then trains
    on the cache it has)."""
    from cosfly_policy.runner import evenly_spaced

    order = np.random.default_rng(cfg.seed).permutation(len(specs))
    block = cfg.round_offset + r
    picks = order[block * cfg.episodes_per_round : (block + 1) * cfg.episodes_per_round]
    return evenly_spaced([specs[i] for i in sorted(picks)], cfg.episodes_per_round)


def run(cfg: DaggerConfig, out: Path) -> Path:
    from cosfly_sim.suites import load_suite

    from cosfly_policy.runner import HISTORY_MODES, parse_view

    if cfg.history not in HISTORY_MODES:
        raise ValueError(f"history must be one of {HISTORY_MODES}, got {cfg.history!r}")
    try:
        parse_view(cfg.view)
    except ValueError as err:
        raise ValueError(f"view: {err}") from None
    if cfg.head != "flow":
        raise ValueError(f"head {cfg.head}: a retrain on cached decisions only (--cache-from)")
    if cfg.fly_flow_steps < 0:
        raise ValueError(
            f"fly_flow_steps: expected 0 (the model's) or more, got {cfg.fly_flow_steps}"
        )
    check_mean_anchor(cfg.mean_anchor)
    if cfg.teacher_overrides and cfg.teacher != "correction":
        raise ValueError(f"teacher_overrides: the correction teacher's, not {cfg.teacher}'s")
    correction = cfg.teacher_config()  # ValueError naming a bad field, before any flight
    out.mkdir(parents=True, exist_ok=True)
    stored = out / "dagger_config.json"
    # Fields added since a run started take their defaults, which keep the old behaviour;
    # the worker count may differ (it changes no result), and so may the round count: a
    # round's episodes, mixing rate and steps depend on its index only, so more rounds
    # extend a finished run and fewer stop it early.
    started = (
        {**asdict(DaggerConfig()), **json.loads(stored.read_text())} if stored.exists() else None
    )
    unchanged = {"workers": cfg.workers, "rounds": cfg.rounds}
    if started is not None and {**started, **unchanged} != asdict(cfg):
        raise ValueError(f"{stored}: a resume with a different config (delete {out} or match it)")
    prior_config = cfg.prior_config()
    stored.write_text(json.dumps(asdict(cfg), indent=1))
    specs = [spec for name in cfg.suite.split(",") for spec in load_suite(name).episodes]
    ckpt = out / "round-init"
    if not (ckpt / "config.json").exists():
        save_checkpoint(init_model(cfg.init_from, cfg), ckpt,
                        {"stage": "dagger-init", "prior_config": asdict(prior_config)})  # fmt: skip
    for r in range(cfg.rounds):
        rdir = out / f"round-{r}"
        done = rdir / "done.json"
        if done.exists():
            ckpt = rdir / "checkpoint"
            continue
        rdir.mkdir(exist_ok=True)
        beta = cfg.beta0 * cfg.beta_decay**r
        chosen = round_episodes(specs, cfg, r)
        jobs = []
        for e, spec in enumerate(chosen):
            shard = rdir / f"shard-{e:03d}-{spec.episode_id}"
            if not shard.exists():
                jobs.append((str(ckpt), spec.to_dict(), beta, cfg.seed * 7919 + r * 101 + e,
                             str(shard), cfg.teacher, prior_config, cfg.history,
                             cfg.view, cfg.fly_residual_scale, cfg.fly_flow_steps,
                             correction))  # fmt: skip
        t0 = time.monotonic()
        log.info("round %d: %d episodes to fly (beta %.2f) with %s", r, len(jobs), beta, ckpt)
        with mp.get_context("spawn").Pool(cfg.workers) as pool:
            for k, (eid, n, holds) in enumerate(pool.imap_unordered(collect_episode, jobs)):
                log.info("round %d: [%d/%d] %s: %d samples, %d holds", r, k + 1, len(jobs),
                         eid, n, holds)  # fmt: skip
        collect_s = time.monotonic() - t0
        reads_scene = read_checkpoint_config(ckpt)[0].processing.scene_inputs
        cache = SampleCache(out, scene_inputs=reads_scene)
        trained = rdir / "checkpoint"
        if is_complete(trained):
            # Saved before a stop that came ahead of done.json, or copied in to replay a
            # run's flights (docs/training.md): the round's weights exist, so it flies and
            # caches but does not train again.
            log.info("round %d: %d cached samples; %s exists, kept (not retrained)", r,
                     len(cache), trained)  # fmt: skip
            stats = {"retrained": False}
        else:
            log.info("round %d: training on %d cached samples", r, len(cache))
            model = load_checkpoint(ckpt)
            progress = rdir / "train-progress.pt"
            stats = train_round(model, cache, cfg, r, progress)
            save_checkpoint(model, trained, round_metadata(f"dagger-{r}", cfg, stats))
            progress.unlink(missing_ok=True)
        ckpt = trained
        done.write_text(json.dumps({"round": r, "beta": beta, "samples": len(cache),
                                    "collect_s": round(collect_s, 1), **stats}, indent=1))  # fmt: skip
        log.info("round %d done: %s", r, json.loads(done.read_text()))
    return ckpt


def checkpoint_io(head: str):
    """(load, save) for a checkpoint of this head: CosFly-VLA's or the token head's."""
    if head == "tokens":
        from cosfly_policy.policies.openvla_style import (
            load_openvla_checkpoint,
            save_openvla_checkpoint,
        )

        return load_openvla_checkpoint, save_openvla_checkpoint
    return load_checkpoint, save_checkpoint


def retrain(cfg: DaggerConfig, cache_dir: Path | list[Path], out: Path) -> Path:
    """An ablation on other runs' decisions: the same init and step budget
    (rounds x steps_per_round), this config's parameterisation, no new flights."""
    out.mkdir(parents=True, exist_ok=True)
    ckpt = out / "checkpoint"
    if (ckpt / "config.json").exists():
        return ckpt
    if cfg.head not in ("flow", "tokens"):
        raise ValueError(f"head: expected 'flow' or 'tokens', got {cfg.head!r}")
    if cfg.head == "tokens" and cfg.label_scale != 1.0:
        raise ValueError("head tokens: the bins cover the unscaled range; use label_scale 1")
    if cfg.head == "tokens" and cfg.mean_anchor:
        raise ValueError("head tokens: mean_anchor anchors a flow; use 0")
    check_mean_anchor(cfg.mean_anchor)
    caches = cache_dir if isinstance(cache_dir, list) else [cache_dir]
    if cfg.head == "tokens" and is_token_checkpoint(cfg.init_from):
        model = continue_token_head(cfg)
        cache = SampleCache(caches, model_config=model.config.vla)
    else:
        model = init_model(cfg.init_from, cfg)
        cache = SampleCache(caches, model_config=model.config)
        if cfg.head == "tokens":
            model = token_head_over(model)
    if not len(cache):
        raise ValueError(f"no cached decisions (round-*/shard-*) under {cache_dir}")
    budget = DaggerConfig(**{**asdict(cfg), "steps_per_round": cfg.rounds * cfg.steps_per_round})
    log.info("retrain: %d steps on %d cached decisions of %s", budget.steps_per_round,
             len(cache), cache_dir)  # fmt: skip
    progress = out / "train-progress.pt"
    stats = train_round(model, cache, budget, 0, progress)
    _, save = checkpoint_io(cfg.head)
    labelled = replace(
        cfg,
        teacher=cache_teachers(caches) or cfg.teacher,
        teacher_overrides=cache_teachers(caches, "teacher_overrides", " | "),
    )
    save(model, ckpt, round_metadata("dagger-retrain", labelled, stats))
    progress.unlink(missing_ok=True)
    (out / "retrain.json").write_text(json.dumps({"cache": [str(c) for c in caches],
                                                  **asdict(labelled), **stats}, indent=1))  # fmt: skip
    return ckpt


def cache_teachers(caches: list[Path], key: str = "teacher", sep: str = ",") -> str:
    """Who labelled these runs' decisions (``key`` of their dagger_config.json: the teacher,
    or its ``teacher_overrides``; joined by ``sep`` where they differ), "" where no run
    says: a retrain's labels are theirs, not the retrain's flags'."""
    values = []
    for run in caches:
        path = Path(run) / "dagger_config.json"
        if path.exists():
            value = json.loads(path.read_text()).get(key, "")
            value = ";".join(override_items(value)) if key == "teacher_overrides" else value
            if value and value not in values:
                values.append(value)
    return sep.join(values)


OPTION_HELP = {
    "init_from": "checkpoint to start from (default: checkpoints/sft-v1)",
    "suite": "suite(s) the rounds fly, comma-separated",
    "rounds": "aggregation rounds (with --cache-from: rounds x steps is the step budget)",
    "episodes_per_round": "episodes flown per round",
    "beta0": "chance that the teacher flies a step in round 0",
    "beta_decay": "beta's factor per round",
    "steps_per_round": "training steps after each round",
    "batch_size": "samples per training step",
    "lr": "peak learning rate (cosine decay within a round)",
    "weight_decay": "AdamW weight decay",
    "workers": "episodes flown at once (processes)",
    "seed": "seeds the episode order, the mixing draws and training",
    "egocentric": "state rows and chunk in the UAV's heading frame (true / false)",
    "target_features": "the back-projected target as state features (true / false)",
    "prior": "action prior the residual is predicted over: pursuit or none",
    "teacher": "who labels the visited steps: expert, correction or scene",
    "prior_overrides": "the student prior's PursuitConfig fields, e.g. open_streets=false",
    "teacher_overrides": "the correction teacher's CorrectionConfig fields in the rounds, "
    "';'-separated, e.g. 'lateral_m=-9,-6,-3,0,3,6,9;vertical_m=-2,0,2,4,6,8'",
    "label_scale": "multiply the model-space action labels (flow head)",
    "action_loss_only": "train without the box and visibility losses (true / false)",
    "mean_anchor": "share of each batch trained at the served point, x0 = 0 and t = 0 (flow)",
    "direct_pool": "the action expert's direct path: -1 the init's, 0 off, or the px block it "
    "pools the newest frame over (it also reads the state rows)",
    "head": "flow (CosFly-VLA) or tokens (the OpenVLA-style head; with --cache-from)",
    "box_frame": "image, or crop: the box relative to the crop around the last known box",
    "history": "history the rounds' windows carry: truth, or predicted (the policy's own boxes)",
    "view": "render only what the model consumes: 160x90 or 320x180 (default: 640x360 frames)",
    "fly_residual_scale": "the share of the learned residual the rounds fly",
    "fly_flow_steps": "the flow expert's Euler steps the rounds fly (0: the model config's)",
    "keep_residual": "start from the init's residual instead of zero (same layout only)",
    "round_offset": "round r flies block round_offset + r of the seeded episode order "
    "(another collection over the same suites flies other episodes)",
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cosfly-train dagger",
        description="Closed-loop data aggregation with a privileged teacher (resumable): "
        "fly the policy, label every visited decision with the teacher's chunk, cache the "
        "model's inputs, fine-tune; or, with --cache-from, retrain on cached decisions.",
    )
    p.add_argument("--out", required=True, help="run folder (cache shards, checkpoints)")
    p.add_argument("--export", default=None, help="copy the final checkpoint here")
    p.add_argument("--serve-residual-scale", type=float, default=None,
                   help="with --export: the residual_scale the exported checkpoint is served "
                   "with (metadata; default: 1, the residual as trained)")  # fmt: skip
    p.add_argument("--serve-flow-steps", type=int, default=None,
                   help="with --export: the flow expert's Euler steps the exported checkpoint "
                   "is served with (metadata; default: the model config's)")  # fmt: skip
    p.add_argument("--cache-from", default=None,
                   help="retrain on these runs' cached decisions (comma-separated run "
                        "folders), fly nothing")  # fmt: skip
    defaults = DaggerConfig()
    for name, value in asdict(defaults).items():
        kind = type(value)
        flag, text = f"--{name.replace('_', '-')}", OPTION_HELP[name]
        text += " (default: %(default)s)" if value != "" else ""
        if kind is bool:
            p.add_argument(flag, type=parse_bool, default=value, help=text)
        else:
            p.add_argument(flag, type=kind, default=value, help=text)
    return p


def parse_bool(text: str) -> bool:
    """A boolean option's value: true / false (also 1 / 0, yes / no)."""
    value = {"1": True, "true": True, "yes": True, "0": False, "false": False, "no": False}
    if text.lower() not in value:
        raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
    return value[text.lower()]


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    args = vars(build_parser().parse_args(argv))
    out = Path(args.pop("out"))
    export = args.pop("export")
    cache_from = args.pop("cache_from")
    serve_scale = args.pop("serve_residual_scale")
    serve_steps = args.pop("serve_flow_steps")
    if serve_steps is not None and serve_steps < 1:
        print("cosfly-train dagger: error: --serve-flow-steps must be at least 1", file=sys.stderr)
        return 2
    try:
        if cache_from:
            caches = [Path(c) for c in cache_from.split(",") if c]
            ckpt = retrain(DaggerConfig(**args), caches, out)
        else:
            ckpt = run(DaggerConfig(**args), out)
    except ValueError as exc:
        print(f"cosfly-train dagger: error: {exc}", file=sys.stderr)
        return 2
    if export:
        served = {} if serve_scale is None else {"residual_scale": serve_scale}
        if serve_steps is not None:
            served["flow_steps"] = serve_steps
        load, save = checkpoint_io(args["head"])
        model = load(ckpt)
        save(model, export, {**model.metadata, **served})
        log.info("exported %s -> %s", ckpt, export)
    print(f"final checkpoint: {ckpt}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
