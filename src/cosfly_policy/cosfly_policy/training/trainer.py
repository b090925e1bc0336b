"""The training loop shared by every stage: data-parallel, resumable, logged.

``run_stage(stage, cfg)`` writes ``<out_dir>/<stage>/``::

    train_config.json   the stage config; resuming with a different one is an error that
                        names every differing field
    checkpoint/         the model (checkpoint.py format), loadable by CosFlyVLAPolicy
    state.pt            optimizer + step (torch.load(weights_only=True))
    loss.jsonl          one line per step: losses, lr, samples/s, skipped samples
    loss.png            the loss curves
    DONE                written when the stage finished

Data parallel: launched by ``torchrun --nproc_per_node N cosfly-train STAGE`` (or any
launcher that sets RANK / WORLD_SIZE / MASTER_ADDR / MASTER_PORT), torch DDP with gloo on
CPU and nccl on CUDA. Every rank draws the same global batch for a step (a pure function of
seed and step) and takes its slice, and objective.py normalises globally, so N ranks train
exactly like one process with the same global batch.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections import Counter
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from cosfly_policy.models.cosfly_vla.checkpoint import (
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
)
from cosfly_policy.models.cosfly_vla.configuration import config_differences
from cosfly_policy.models.cosfly_vla.modeling import CosFlyVLA
from cosfly_policy.policies.openvla_style import (
    OpenVLAStyle,
    OpenVLAStyleConfig,
    load_openvla_checkpoint,
    save_openvla_checkpoint,
)
from cosfly_policy.training.buckets import BUCKETS, CurriculumSampler, CurriculumWeights
from cosfly_policy.training.dataset import DataError, SampleDataset
from cosfly_policy.training.objective import Objective, reduce_for_log, sample_noise
from cosfly_policy.training.samples import SAMPLES_DIR
from cosfly_policy.training.stages import (
    PREVIOUS,
    StageConfig,
    config_to_dict,
    model_config,
    set_trainable,
    vla_config,
)

log = logging.getLogger(__name__)

RESUME_EXEMPT = {"device", "out_dir"}  # may change between a run and its resume (a moved run)


class ConfigMismatch(ValueError):
    """Resuming a stage with a config that differs from the one it started with."""


def setup_distributed(device: str) -> tuple[int, int, torch.device]:
    """(rank, world, device); initialises the process group when WORLD_SIZE > 1."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    if world > 1 and not dist.is_initialized():
        backend = "nccl" if device.startswith("cuda") else "gloo"
        dist.init_process_group(backend=backend)
    dev = torch.device(device)
    if dev.type == "cuda":
        dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(dev)
    return rank, world, dev


def stage_dir(cfg: StageConfig, stage: str) -> Path:
    return Path(cfg.out_dir) / stage


def _check_resume(out: Path, cfg: StageConfig) -> bool:
    """True if ``out`` holds a run of this config to resume; raises ConfigMismatch naming
    the fields if it holds a run of another config."""
    path = out / "train_config.json"
    if not path.is_file():
        return False
    try:
        stored = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ConfigMismatch(f"{path}: unreadable stored config ({exc})") from exc
    now = config_to_dict(cfg)
    diffs = [d for d in config_differences(stored, now) if d.split(":")[0] not in RESUME_EXEMPT]
    if diffs:
        raise ConfigMismatch(
            f"{out}: cannot resume, the config differs from the run's in {len(diffs)} field(s) "
            f"(stored vs now): " + "; ".join(diffs) + ". Use another out_dir or the same config."
        )
    return (out / "state.pt").is_file()


def _datasets(stage: str, cfg: StageConfig, config) -> SampleDataset:
    root = Path(cfg.data_dir)
    samples = root / SAMPLES_DIR
    if stage == "cpt":
        return SampleDataset(root, [samples / "cpt.jsonl"], "cpt", config, cfg.strict_data)
    if stage == "cot":
        return SampleDataset(root, [samples / "cot.jsonl"], "cot", config, cfg.strict_data,
                             predicted_history_p=cfg.predicted_history_p, seed=cfg.seed)  # fmt: skip
    sources = ("sim-expert",) if stage in ("sft-warmup", "sft-natural") else None
    # openvla-style: natural + miner windows, like sft-hard
    return SampleDataset(root, [samples / "sft.jsonl"], "track", config, cfg.strict_data, sources,
                         predicted_history_p=cfg.predicted_history_p, seed=cfg.seed)  # fmt: skip


def _new_model(stage: str, cfg: StageConfig):
    config = model_config(cfg)
    torch.manual_seed(cfg.seed)
    if stage == "openvla-style":
        return OpenVLAStyle(OpenVLAStyleConfig(vla=config))
    return CosFlyVLA(config)


def _load_stage_checkpoint(stage: str, path: Path):
    return load_openvla_checkpoint(path) if stage == "openvla-style" else load_checkpoint(path)


def _save_stage_checkpoint(model, path: Path, metadata: dict) -> None:
    if isinstance(model, OpenVLAStyle):
        save_openvla_checkpoint(model, path, metadata=metadata)
    else:
        save_checkpoint(model, path, metadata=metadata)


def _initial_model(stage: str, cfg: StageConfig, out: Path):
    """A fresh model (seeded), loaded from the init checkpoint where there is one. The CPT
    checkpoint contributes only its backbone (its heads never trained)."""
    model = _new_model(stage, cfg)
    config = vla_config(model)
    init = cfg.init or (
        str(stage_dir(cfg, PREVIOUS[stage]) / "checkpoint") if stage in PREVIOUS else ""
    )
    if not init:
        return model
    if not Path(init).exists():
        if cfg.init:
            raise CheckpointError(f"init checkpoint {init}: no such directory")
        log.warning("%s: no %s checkpoint at %s, starting from a random init", stage,
                    PREVIOUS[stage], init)  # fmt: skip
        return model
    source = load_checkpoint(init)
    ignore = ("loss.",)
    diffs = [d for d in config_differences(source.config.to_dict(), config.to_dict())
             if not d.startswith(ignore)]  # fmt: skip
    if diffs:
        raise CheckpointError(f"init checkpoint {init}: model config differs: " + "; ".join(diffs))
    state = source.state_dict()
    if stage in ("sft-warmup", "openvla-style"):
        state = {k: v for k, v in state.items() if k.startswith("backbone.")}
    missing = model.load_state_dict(state, strict=False).missing_keys
    log.info("%s: started from %s (%d keys kept at init)", stage, init, len(missing))
    return model


def _lr(step: int, cfg: StageConfig) -> float:
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
    return float(cfg.lr * (0.1 + 0.9 * 0.5 * (1 + np.cos(np.pi * min(1.0, progress)))))


class _Batches:
    """The global batch of each step (identical on every rank)."""

    def __init__(self, stage: str, data: SampleDataset, cfg: StageConfig) -> None:
        self.n, self.seed, self.size = len(data), cfg.seed, cfg.batch_size
        self.curriculum = None
        self.bucket_counts: dict[str, int] = {}
        if stage in ("sft-hard", "cot", "openvla-style"):
            weights = CurriculumWeights(
                weights=dict(getattr(cfg, "weights", CurriculumWeights().weights)),
                long_occ_quota=getattr(cfg, "long_occ_quota", 0.15),
            )
            labels = data.buckets()
            self.curriculum = CurriculumSampler(labels, weights, seed=cfg.seed)
            present = Counter(labels)
            empty = [b for b in BUCKETS if not present[b]]
            log.info("%s: windows per bucket %s", stage, dict(present))
            if empty:  # legal (the mass goes to what exists) but never silent
                log.warning("%s: empty bucket(s) %s; their sampling mass goes to the others%s",
                            stage, ", ".join(empty),
                            " (no long_occ window: the 15% quota is not met)"
                            if "long_occ" in empty else "")  # fmt: skip
            self.bucket_counts = {b: present[b] for b in BUCKETS}

    def at(self, step: int) -> np.ndarray:
        if self.curriculum is not None:
            return self.curriculum.sample_at(step, self.size)
        return np.random.default_rng([self.seed, step, 1]).integers(self.n, size=self.size)


def plot_losses(log_path: Path, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()]
    if not rows:
        return
    fig, ax = plt.subplots(figsize=(7, 4))
    steps = [r["step"] for r in rows]
    for key in ("total", "act", "box", "vis", "lm"):
        values = [r.get(key) for r in rows]
        if any(v for v in values if v is not None):
            ax.plot(steps, values, label=key)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.set_title(log_path.parent.name)
    ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    plt.close(fig)


def run_stage(stage: str, cfg: StageConfig, progress: bool = True) -> Path:
    """Train one stage (module docstring); returns its checkpoint directory."""
    from tqdm import tqdm

    rank, world, device = setup_distributed(cfg.device)
    if cfg.batch_size % world:
        raise ValueError(f"batch_size {cfg.batch_size} is not divisible by {world} ranks")
    out = stage_dir(cfg, stage)
    if (out / "DONE").is_file():
        _check_resume(out, cfg)  # a finished run of another config is still an error
        log.info("%s: already finished in %s", stage, out)
        return out / "checkpoint"
    resume = _check_resume(out, cfg)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        (out / "train_config.json").write_text(json.dumps(config_to_dict(cfg), indent=2))

    if resume:
        model = _load_stage_checkpoint(stage, out / "checkpoint")
    else:
        model = _initial_model(stage, cfg, out)
    config = vla_config(model)
    config.loss.lm = cfg.lambda_lm
    trainable = set_trainable(model, stage, cfg)
    model.to(device).train()
    data = _datasets(stage, cfg, config)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    start = 0
    if resume:
        state = torch.load(out / "state.pt", weights_only=True)
        optimizer.load_state_dict(state["optimizer"])
        start = int(state["step"])
        log.info("%s: resuming at step %d from %s", stage, start, out)
        if rank == 0:
            _truncate_log(out / "loss.jsonl", start)
    kinds = {"cpt": "cpt", "openvla-style": "tokens"}
    objective = Objective(model, kinds.get(stage, "sft"))
    wrapped = DistributedDataParallel(objective) if world > 1 else objective
    batches = _Batches(stage, data, cfg)
    if rank == 0:
        log.info("%s: %d samples, %d trainable tensors (%d parameters), %d rank(s)", stage,
                 len(data), len(trainable), sum(p.numel() for p in params), world)  # fmt: skip
    log_file = open(out / "loss.jsonl", "a") if rank == 0 else None
    bar = tqdm(range(start, cfg.steps), desc=stage, unit="step",
               disable=not progress or rank != 0, initial=start, total=cfg.steps)  # fmt: skip
    horizon = config.action_expert.horizon
    seen = 0
    for step in bar:
        t0 = time.perf_counter()
        indices = batches.at(step)[rank::world]
        batch = data.load(indices)
        seen += len(indices)
        # Decided together, so a failing rank never leaves the others waiting in a collective.
        skipped, total, empty = _sum_over_ranks(
            [sum(data.skipped.values()), seen, float(batch is None)], world, device
        )
        if skipped > cfg.max_bad_fraction * max(total, 20):
            raise DataError(f"{stage}: {skipped:.0f} of {total:.0f} samples skipped (over "
                            f"max_bad_fraction {cfg.max_bad_fraction}); first: "
                            f"{data.problems[:3]}")  # fmt: skip
        if empty:
            raise DataError(f"{stage}: step {step}: no sample of a rank's batch could be "
                            f"loaded: {data.problems[-3:]}")  # fmt: skip
        for group in optimizer.param_groups:
            group["lr"] = _lr(step, cfg)
        optimizer.zero_grad(set_to_none=True)
        inputs, targets, kept = batch
        x0, t = sample_noise(cfg.seed, step, kept, horizon)
        terms = wrapped(inputs, targets, x0, t)
        terms["total"].backward()
        if cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        optimizer.step()
        logged = reduce_for_log({k: v.detach() for k, v in terms.items()})
        step_s = time.perf_counter() - t0
        if rank == 0:
            row = {"step": step + 1, **logged, "lr": optimizer.param_groups[0]["lr"],
                   "samples_per_s": cfg.batch_size / step_s if step_s > 0 else 0.0,
                   "skipped": dict(data.skipped), "malformed_lines": data.malformed_lines}  # fmt: skip
            log_file.write(json.dumps(row) + "\n")
            log_file.flush()
            bar.set_postfix(loss=f"{logged['total']:.4f}")
        if (step + 1) % cfg.ckpt_every == 0 or step + 1 == cfg.steps:
            _save(model, optimizer, out, stage, step + 1, rank, data)
    bar.close()
    if rank == 0:
        log_file.close()
        plot_losses(out / "loss.jsonl", out / "loss.png")
        if cfg.steps <= start:
            _save(model, optimizer, out, stage, start, rank, data)
        (out / "DONE").write_text(json.dumps({"steps": cfg.steps, "skipped": dict(data.skipped),
                                              "malformed_lines": data.malformed_lines,
                                              "buckets": batches.bucket_counts,
                                              "problems": data.problems[:20]}, indent=2))  # fmt: skip
    if world > 1:
        dist.barrier()
    return out / "checkpoint"


def _sum_over_ranks(values: list[float], world: int, device=None) -> list[float]:
    if world == 1:
        return [float(v) for v in values]
    t = torch.tensor(values, dtype=torch.float64, device=device)  # nccl: a CUDA tensor
    dist.all_reduce(t)
    return t.tolist()


def _truncate_log(path: Path, last_step: int) -> None:
    """Drop log rows past the checkpoint a resumed run restarts from."""
    if not path.is_file():
        return
    keep = [
        x for x in path.read_text().splitlines() if x.strip() and json.loads(x)["step"] <= last_step
    ]
    path.write_text("".join(x + "\n" for x in keep))


def _save(model, optimizer, out: Path, stage: str, step: int, rank: int, data) -> None:
    if rank != 0:
        return
    meta = {"stage": stage, "step": step, "skipped_samples": dict(data.skipped)}
    _save_stage_checkpoint(model, out / "checkpoint", meta)
    tmp = out / "state.pt.tmp"
    torch.save({"optimizer": optimizer.state_dict(), "step": step}, tmp)
    tmp.replace(out / "state.pt")
