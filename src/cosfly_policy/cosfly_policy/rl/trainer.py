"""The EG-FPO loop: collect groups, compute advantages, update the action expert, reload.

Per iteration i:
1. ship the trainable weights (version v) to the workers (hot reload);
2. collect ``groups_per_iteration`` groups of K online rollouts + 1 expert anchor, seeded
   from (seed, i, group, member);
3. group-relative advantages per group, broadcast over each trajectory's steps; any
   non-finite return or advantage skips the update with a log line;
4. old log-probs of every step from the first epoch's own forward passes (before any step);
5. ``epochs`` passes of minibatched clipped-surrogate steps on the action expert, stopping
   early when the approx KL over the online steps of a minibatch exceeds ``kl_limit``;
6. v += 1, log a JSONL row, checkpoint (safetensors) and redraw the curves.

Run folder: ``log.jsonl``, ``curves.png``, ``checkpoints/iter_NNNN/`` (trainable.safetensors,
optimizer.pt read back with weights_only=True, state.json), ``checkpoints/latest.json``,
and for CosFly-VLA ``model/`` (a full cosfly-vla checkpoint of the latest weights).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from cosfly_policy.rl.actor import trainable_state
from cosfly_policy.rl.config import RESUMABLE_CHANGES, RLConfig
from cosfly_policy.rl.egfpo import egfpo_loss, gaussian_log_prob, group_advantages
from cosfly_policy.rl.mining import FailureMiner
from cosfly_policy.rl.rollout import RolloutTask, Trajectory, rollout_seed

log = logging.getLogger("cosfly-rl")

PLOTTED = (("return_mean", "return (online)"), ("sr", "success rate (online)"),
           ("collision_rate", "collision rate (online)"), ("approx_kl", "approx KL (online)"),
           ("clip_fraction", "clip fraction"))  # fmt: skip


@dataclasses.dataclass
class UpdateStats:
    skipped: bool = False
    reason: str = ""
    approx_kl: float = 0.0
    clip_fraction: float = 0.0
    loss: float = 0.0
    gradient_steps: int = 0
    early_stop: bool = False


class EGFPOTrainer:
    def __init__(
        self, cfg: RLConfig, factory: Any, specs: list, pool: Any, progress: bool = True
    ) -> None:
        cfg.validate()
        if not specs:
            raise ValueError("no start conditions to train on")
        self.cfg, self.factory, self.specs, self.pool = cfg, factory, specs, pool
        self.progress = progress
        self.actor = factory.build_actor()
        params = [p for p in self.actor.trainable().parameters() if p.requires_grad]
        self.optimizer = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=0.0)
        self.miner = FailureMiner([str(s.episode_id) for s in specs], cfg.mining)
        if cfg.mining_init:
            n = self.miner.seed_from_results(cfg.mining_init)
            log.info("failure mining: %d start conditions scored from %s (%d failures)",
                     n, cfg.mining_init, sum(v > 0 for v in self.miner.scores.values()))  # fmt: skip
        self.version = 0
        self.iteration = 0  # the next iteration to run
        self.out = Path(cfg.out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        if cfg.resume:
            self.resume()

    # --- one iteration -----------------------------------------------------------------
    def tasks(self, iteration: int) -> list[RolloutTask]:
        cfg = self.cfg
        rng = np.random.default_rng([cfg.seed, iteration, 7919])
        picks = self.miner.pick(rng, cfg.groups_per_iteration)
        out = []
        for g, idx in enumerate(picks):
            for m in range(cfg.k + 1):
                out.append(RolloutTask(
                    spec=self.specs[int(idx)], iteration=iteration, group=g, member=m,
                    expert=m == cfg.k, seed=rollout_seed(cfg.seed, iteration, g, m),
                    sigma=cfg.sigma, scored_rows=cfg.scored_rows,
                ))  # fmt: skip
        return out

    def run_iteration(self) -> dict:
        i = self.iteration
        t0 = time.perf_counter()
        collect_version = self.version
        self.pool.broadcast(trainable_state(self.actor), self.version)
        result = self.pool.collect(self.tasks(i))
        t_collect = time.perf_counter() - t0
        trajs = result.trajectories
        self.observe_failures(trajs)
        stats = self.update(trajs)
        t_update = time.perf_counter() - t0 - t_collect
        if not stats.skipped:
            self.version += 1
        online = [t for t in trajs if not t.expert]
        expert = [t for t in trajs if t.expert]
        row = {
            "iteration": i,
            "version": self.version,
            "rollouts": len(trajs),
            "dropped": len(result.dropped),
            "stale": sum(t.version != collect_version for t in trajs),
            "steps": int(sum(t.length for t in trajs)),
            "return_mean": _mean([t.ret for t in online]),
            "return_expert": _mean([t.ret for t in expert]),
            "sr": _mean([float(t.success) for t in online]),
            "sr_expert": _mean([float(t.success) for t in expert]),
            "collisions": sum(t.collision for t in online),
            "collision_rate": _mean([float(t.collision) for t in online]),
            "starts": sorted({t.episode_id for t in online}),
            **dataclasses.asdict(stats),
            "collect_s": t_collect,
            "update_s": t_update,
            "rollouts_per_s": len(trajs) / max(t_collect, 1e-9),
            "kl_limit": self.cfg.kl_limit,
        }
        self.iteration += 1
        with open(self.out / "log.jsonl", "a") as fh:
            fh.write(_json_line(row) + "\n")
        if self.cfg.checkpoint_every and self.iteration % self.cfg.checkpoint_every == 0:
            self.save()
        return row

    def observe_failures(self, trajs: list[Trajectory]) -> None:
        groups: dict[int, list[Trajectory]] = defaultdict(list)
        for t in trajs:
            if not t.expert:
                groups[t.group].append(t)
        for g in sorted(groups):
            self.miner.observe(groups[g][0].episode_id, [t.success for t in groups[g]])

    def update(self, trajs: list[Trajectory]) -> UpdateStats:
        cfg = self.cfg
        if not trajs:
            log.warning("iteration %d: no rollouts survived; skipping the update", self.iteration)
            return UpdateStats(skipped=True, reason="no rollouts")
        groups: dict[int, list[Trajectory]] = defaultdict(list)
        for t in trajs:
            groups[t.group].append(t)
        ordered, advantages = [], []
        for g in sorted(groups):
            members = groups[g]
            returns = torch.tensor([t.ret for t in members], dtype=torch.float64)
            adv = group_advantages(returns, cfg.adv_eps)
            if not (torch.all(torch.isfinite(returns)) and torch.all(torch.isfinite(adv))):
                log.warning(
                    "iteration %d: non-finite returns or advantages in group %d (returns %s); "
                    "skipping the update", self.iteration, g, returns.tolist(),
                )  # fmt: skip
                return UpdateStats(skipped=True, reason=f"non-finite returns in group {g}")
            ordered += members
            advantages += [float(a) for a in adv]
        lengths = [t.length for t in ordered]
        adv = torch.repeat_interleave(torch.tensor(advantages), torch.tensor(lengths))
        cond = torch.from_numpy(np.concatenate([t.cond for t in ordered]))
        actions = torch.from_numpy(np.concatenate([t.actions for t in ordered]))
        online = torch.repeat_interleave(
            torch.tensor([not t.expert for t in ordered]), torch.tensor(lengths)
        )
        sigma = torch.repeat_interleave(
            torch.tensor([t.sigma for t in ordered]), torch.tensor(lengths)
        ).view(-1, 1, 1)
        logp_old = torch.from_numpy(np.concatenate([t.logp_old for t in ordered])).double()
        stale = torch.repeat_interleave(
            torch.tensor([not t.expert and t.version != self.version for t in ordered]),
            torch.tensor(lengths),
        )
        n = adv.shape[0]
        gen = torch.Generator().manual_seed(rollout_seed(cfg.seed, self.iteration, 2**31 - 1, 0))
        batches = list(torch.randperm(n, generator=gen).split(cfg.minibatch))
        # Old log-probs from the very forward pass the first gradient step makes (same weights,
        # inputs, batch shapes, eval mode), so at lr 0 the ratio is exactly 1; the anchor has
        # no behaviour log-prob at all. Only steps collected by an older version (a late Ray
        # worker) keep the log-prob they were sampled with.
        with torch.no_grad():
            for mb in batches:
                mu = self.actor.mean(cond[mb])
                fresh = gaussian_log_prob(
                    actions[mb], mu, sigma[mb].to(mu.dtype), cfg.scored_rows
                ).double()
                logp_old[mb] = torch.where(stale[mb], logp_old[mb], fresh)
        if not bool(torch.all(torch.isfinite(logp_old))):
            log.warning("iteration %d: non-finite log-probs; skipping the update", self.iteration)
            return UpdateStats(skipped=True, reason="non-finite log-probs")

        stats = UpdateStats()
        params = [p for p in self.actor.trainable().parameters() if p.requires_grad]
        kls, clips, losses = [], [], []
        for epoch in range(cfg.epochs):
            # Each epoch visits the same minibatches in a new order.
            order = torch.randperm(len(batches), generator=gen) if epoch else range(len(batches))
            for mb in (batches[int(j)] for j in order):
                mu = self.actor.mean(cond[mb])
                logp = gaussian_log_prob(
                    actions[mb], mu, sigma[mb].to(mu.dtype), cfg.scored_rows
                ).double()
                out = egfpo_loss(logp, logp_old[mb], adv[mb], online[mb], cfg.egfpo())
                kls.append(out.approx_kl)
                if out.approx_kl > cfg.kl_limit:
                    stats.early_stop = True
                    log.info("iteration %d: approx KL %.4f > %.4f after %d steps; stopping",
                             self.iteration, out.approx_kl, cfg.kl_limit, stats.gradient_steps)  # fmt: skip
                    break
                if not torch.isfinite(out.loss):
                    # Weights already stepped stay (and get a new version); none: skipped.
                    log.warning("iteration %d: non-finite loss after %d steps; stopping the "
                                "update", self.iteration, stats.gradient_steps)  # fmt: skip
                    stats.early_stop, stats.reason = True, "non-finite loss"
                    stats.skipped = stats.gradient_steps == 0
                    break
                self.optimizer.zero_grad(set_to_none=True)
                out.loss.backward()
                torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
                self.optimizer.step()
                stats.gradient_steps += 1
                clips.append(out.clip_fraction)
                losses.append(out.loss.item())
            if stats.early_stop:
                break
        stats.approx_kl = kls[-1] if kls else 0.0
        stats.clip_fraction = _mean(clips)
        stats.loss = _mean(losses)
        return stats

    # --- the whole run -----------------------------------------------------------------
    def train(self) -> list[dict]:
        rows = []
        todo = range(self.iteration, self.cfg.iterations)
        bar = tqdm(todo, desc="EG-FPO", disable=not self.progress)
        for _ in bar:
            row = self.run_iteration()
            rows.append(row)
            bar.set_postfix(ret=f"{row['return_mean']:.2f}", sr=f"{row['sr']:.2f}",
                            kl=f"{row['approx_kl']:.3f}", drop=row["dropped"])  # fmt: skip
            log.info("iteration %d: %s", row["iteration"], json.dumps(
                {k: row[k] for k in ("version", "rollouts", "dropped", "return_mean",
                                     "return_expert", "sr", "approx_kl", "clip_fraction",
                                     "skipped")}))  # fmt: skip
        if rows and (self.out / "log.jsonl").exists():
            plot_curves(self.out / "log.jsonl", self.out / "curves.png")
        return rows

    # --- checkpoints ---------------------------------------------------------------------
    def save(self) -> Path:
        path = self.out / "checkpoints" / f"iter_{self.iteration - 1:04d}"
        path.mkdir(parents=True, exist_ok=True)
        save_file(trainable_state(self.actor), str(path / "trainable.safetensors"))
        torch.save(self.optimizer.state_dict(), path / "optimizer.pt")
        state = {"iteration": self.iteration, "version": self.version,
                 "config": dataclasses.asdict(self.cfg), "failure_scores": self.miner.state()}  # fmt: skip
        (path / "state.json").write_text(json.dumps(state, indent=2))
        tmp = self.out / "checkpoints" / "latest.json.tmp"
        tmp.write_text(json.dumps({"path": path.name}))
        tmp.replace(self.out / "checkpoints" / "latest.json")  # atomic
        export = getattr(self.factory, "export", None)
        if export is not None:
            export(self.actor, self.out / "model", {"stage": "rl", "version": self.version})
        return path

    def resume(self) -> bool:
        latest = self.out / "checkpoints" / "latest.json"
        if not latest.is_file():
            return False
        path = self.out / "checkpoints" / json.loads(latest.read_text())["path"]
        state = json.loads((path / "state.json").read_text())
        saved, now = state["config"], dataclasses.asdict(self.cfg)
        defaults = dataclasses.asdict(RLConfig())  # fields newer than the run: their defaults
        diffs = [k for k in now
                 if k not in RESUMABLE_CHANGES and saved.get(k, defaults[k]) != now[k]]  # fmt: skip
        if diffs:
            raise ValueError(
                f"{path}: cannot resume, the config differs in "
                + ", ".join(f"{k} ({saved.get(k)!r} vs {now[k]!r})" for k in diffs)
                + "; use another out_dir or resume=false"
            )
        self.actor.load_trainable(load_file(str(path / "trainable.safetensors")), state["version"])
        self.optimizer.load_state_dict(torch.load(path / "optimizer.pt", weights_only=True))
        self.iteration, self.version = int(state["iteration"]), int(state["version"])
        self.miner.load_state(state.get("failure_scores", self.miner.state()))
        log.info("resumed from %s (iteration %d, version %d)", path, self.iteration, self.version)
        return True


def _mean(values: list[float]) -> float:
    return float(np.mean(values)) if values else float("nan")


def _json_line(row: dict) -> str:
    """One JSONL line; NaN (an empty mean) becomes null, since bare NaN is not JSON."""
    clean = {k: None if isinstance(v, float) and not np.isfinite(v) else v for k, v in row.items()}
    return json.dumps(clean, allow_nan=False)


def read_log(path: str | Path) -> list[dict]:
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


def plot_curves(log_path: str | Path, png_path: str | Path) -> Path:
    """Return, SR, KL and clip fraction per iteration from a run's log.jsonl."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_log(log_path)
    fig, axes = plt.subplots(1, len(PLOTTED), figsize=(4 * len(PLOTTED), 3))
    its = [r["iteration"] for r in rows]
    for ax, (key, title) in zip(axes, PLOTTED, strict=True):
        values = [r.get(key, math.nan) for r in rows]
        ax.plot(its, values, marker="o")
        if key == "return_mean":
            ax.plot(its, [r.get("return_expert", math.nan) for r in rows], "--", label="anchor")
            ax.legend()
        if key == "approx_kl" and rows:
            limit = rows[-1].get("kl_limit")
            if limit:
                ax.axhline(limit, color="grey", linestyle=":", label="KL limit")
                ax.legend()
        ax.set_title(title)
        ax.set_xlabel("iteration")
    fig.tight_layout()
    fig.savefig(png_path, dpi=80)
    plt.close(fig)
    return Path(png_path)
