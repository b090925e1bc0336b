"""The EG-FPO loop on the simulator-free toy problem: learning, NaN guard, resume."""

from __future__ import annotations

import json
import math

import numpy as np
import torch
from cosfly_policy.rl.config import RLConfig
from cosfly_policy.rl.rollout import RolloutTask
from cosfly_policy.rl.toy import ToyEnv
from cosfly_policy.rl.trainer import EGFPOTrainer, read_log
from cosfly_policy.rl.workers import InProcessPool, ToyFactory
from rl_helpers import SPECS, toy_config

torch.set_num_threads(1)


def trainer(cfg: RLConfig, factory: ToyFactory | None = None) -> EGFPOTrainer:
    factory = factory or ToyFactory(actor_seed=cfg.seed)
    return EGFPOTrainer(cfg, factory, SPECS, InProcessPool(factory), progress=False)


def greedy_reward(actor) -> float:
    """Mean step reward of the deterministic mean on fixed states (no sampling noise)."""
    env, total, n = ToyEnv(), 0.0, 0
    for spec in SPECS:
        obs = env.reset(RolloutTask(spec, 0, 0, 0, False, 0, 0.0))
        for _ in range(env.dims.steps):
            with torch.no_grad():
                mu = actor.mean(actor.observe(obs).cond.unsqueeze(0))[0]
            out = env.step(actor.to_wire(mu), None)
            total, n, obs = total + out.reward, n + 1, out.obs
    return total / n


def test_a_few_iterations_increase_the_toy_reward(tmp_path):
    t = trainer(toy_config(tmp_path, iterations=6))
    before = greedy_reward(t.actor)
    rows = t.train()
    after = greedy_reward(t.actor)
    assert after > before + 0.3 * abs(before), (before, after)
    assert [r["version"] for r in rows] == list(range(1, 7))
    assert all(r["dropped"] == 0 and not r["skipped"] for r in rows)
    # every online rollout was collected with the version current at its iteration
    assert all(r["stale"] == 0 for r in rows)
    assert rows[-1]["return_mean"] > rows[0]["return_mean"]
    logged = read_log(tmp_path / "log.jsonl")
    assert [r["iteration"] for r in logged] == list(range(6))
    assert {"return_mean", "sr", "approx_kl", "clip_fraction"} <= set(logged[0])
    assert (tmp_path / "curves.png").stat().st_size > 1000


def test_kl_limit_stops_the_update_early(tmp_path):
    t = trainer(toy_config(tmp_path, iterations=1, lr=0.2, kl_limit=1e-4))
    row = t.run_iteration()
    assert row["early_stop"] and row["approx_kl"] > 1e-4
    assert row["gradient_steps"] < 3 * math.ceil(row["steps"] / 16)


def test_nan_return_skips_the_update(tmp_path, caplog):
    t = trainer(toy_config(tmp_path))
    result = t.pool.collect(t.tasks(0))
    result.trajectories[1].rewards[0] = np.nan
    before = {k: v.clone() for k, v in t.actor.trainable().state_dict().items()}
    with caplog.at_level("WARNING", logger="cosfly-rl"):
        stats = t.update(result.trajectories)
    assert stats.skipped and "non-finite" in stats.reason
    assert "skipping the update" in caplog.text
    after = t.actor.trainable().state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_all_equal_returns_do_not_move_the_policy(tmp_path):
    t = trainer(toy_config(tmp_path))
    result = t.pool.collect(t.tasks(0))
    for traj in result.trajectories:
        traj.rewards[:] = 0.0  # every group's returns equal -> zero advantages
    before = {k: v.clone() for k, v in t.actor.trainable().state_dict().items()}
    stats = t.update(result.trajectories)
    assert not stats.skipped and stats.loss == 0.0
    after = t.actor.trainable().state_dict()
    assert all(torch.allclose(before[k], after[k]) for k in before)


def test_in_process_rollout_failure_is_dropped_and_counted(tmp_path):
    factory = ToyFactory(crash_on=((0, 1, 0),))  # raises in the driver process
    t = trainer(toy_config(tmp_path, iterations=1), factory)
    row = t.run_iteration()
    assert row["dropped"] == 1 and row["rollouts"] == 3 * 4 - 1
    assert not row["skipped"]


def test_resume_continues_exactly(tmp_path):
    straight = trainer(toy_config(tmp_path / "a", iterations=3))
    straight.train()
    first = trainer(toy_config(tmp_path / "b", iterations=1))
    first.train()
    resumed = trainer(toy_config(tmp_path / "b", iterations=3, resume=True))
    assert resumed.iteration == 1 and resumed.version == 1
    resumed.train()
    a, b = straight.actor.trainable().state_dict(), resumed.actor.trainable().state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)
    rows_a, rows_b = read_log(tmp_path / "a" / "log.jsonl"), read_log(tmp_path / "b" / "log.jsonl")
    assert [r["return_mean"] for r in rows_a] == [r["return_mean"] for r in rows_b]
    state = json.loads((tmp_path / "b" / "checkpoints" / "iter_0002" / "state.json").read_text())
    assert state["version"] == 3
