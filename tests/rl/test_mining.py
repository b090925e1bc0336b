"""Failure mining (rl/mining.py) and the executed-row proxy (gaussian_log_prob rows=1)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from cosfly_policy.rl.egfpo import gaussian_log_prob
from cosfly_policy.rl.mining import FailureMiner
from cosfly_policy.rl.trainer import EGFPOTrainer
from cosfly_policy.rl.workers import InProcessPool, ToyFactory
from rl_helpers import SPECS, toy_config

torch.set_num_threads(1)
IDS = [f"ep-{i}" for i in range(10)]


def results_file(path, failures: set[str]):
    rows = [{"episode_id": i, "sr": i not in failures, "valid": True} for i in IDS]
    rows.append({"episode_id": "elsewhere", "sr": False, "valid": True})  # not a start
    path.write_text(json.dumps({"episodes": rows}))
    return path


def test_mined_groups_come_from_the_seeded_failures(tmp_path):
    miner = FailureMiner(IDS, share=1.0)
    assert miner.seed_from_results(results_file(tmp_path / "r.json", {"ep-3", "ep-7"})) == 10
    picks = miner.pick(np.random.default_rng(0), 40)
    assert {IDS[i] for i in picks} == {"ep-3", "ep-7"}
    half = FailureMiner(IDS, share=0.5)
    half.seed_from_results(tmp_path / "r.json")
    picks = half.pick(np.random.default_rng(1), 40)
    assert {IDS[i] for i in picks[:20]} == {"ep-3", "ep-7"}
    assert len({IDS[i] for i in picks[20:]}) > 2  # the uniform half reaches the rest


def test_no_share_or_no_failure_is_the_uniform_draw():
    uniform = np.random.default_rng(5).choice(len(IDS), size=4, replace=False).tolist()
    assert FailureMiner(IDS, share=0.0).pick(np.random.default_rng(5), 4) == uniform
    # nothing scored yet: every group uniform even at share 1
    assert FailureMiner(IDS, share=1.0).pick(np.random.default_rng(5), 4) == uniform


def test_scores_follow_the_groups_and_bad_files_are_named(tmp_path):
    miner = FailureMiner(IDS, share=1.0)
    miner.observe("ep-1", [False, False, True, False])
    assert miner.scores["ep-1"] == pytest.approx(0.75)
    miner.observe("ep-1", [True] * 4)
    assert miner.scores["ep-1"] == pytest.approx(0.375)  # an average, not a reset
    bad = tmp_path / "bad.json"
    bad.write_text("[{]")
    with pytest.raises(ValueError, match="bad.json"):
        miner.seed_from_results(bad)


def test_executed_row_log_prob_ignores_the_rows_never_flown():
    gen = torch.Generator().manual_seed(0)
    mean = torch.randn(3, 8, 4, generator=gen)
    action = mean + 0.1 * torch.randn(3, 8, 4, generator=gen)
    other = action.clone()
    other[:, 1:] += 5.0
    row0 = gaussian_log_prob(action, mean, 0.1, rows=1)
    assert torch.equal(row0, gaussian_log_prob(other, mean, 0.1, rows=1))
    expected = torch.distributions.Normal(mean[:, :1], 0.1).log_prob(action[:, :1]).sum((1, 2))
    assert torch.allclose(row0, expected)
    assert not torch.allclose(gaussian_log_prob(action, mean, 0.1), row0)


def test_mining_and_executed_rows_at_lr_zero_keep_the_ratio_one_and_resume(tmp_path):
    results = tmp_path / "r.json"
    results.write_text(json.dumps({"episodes": [{"episode_id": "toy-2", "sr": False}]}))
    cfg = toy_config(tmp_path / "run", iterations=2, lr=0.0, mining=1.0,
                     mining_init=str(results), scored_rows=1)  # fmt: skip
    factory = ToyFactory(actor_seed=0)
    t = EGFPOTrainer(cfg, factory, SPECS, InProcessPool(factory), progress=False)
    row = t.run_iteration()
    assert row["starts"] == ["toy-2"]  # every group mined from the one known failure
    assert row["approx_kl"] == 0.0 and row["clip_fraction"] == 0.0
    t.run_iteration()
    scores = t.miner.state()
    cfg.resume = True
    again = EGFPOTrainer(cfg, factory, SPECS, InProcessPool(factory), progress=False)
    assert again.iteration == 2 and again.miner.state() == scores
