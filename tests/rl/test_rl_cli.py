"""``cosfly-train rl``: config overrides, bad fields, the hook in the training CLI."""

from __future__ import annotations

import pytest
import torch
from cosfly_policy.rl import cli as rl_cli
from cosfly_policy.rl.trainer import read_log
from cosfly_policy.training import cli as train_cli

torch.set_num_threads(1)


def test_toy_run_through_the_training_cli_and_resume(tmp_path):
    args = ["rl", "--set", "env=toy", "--set", "iterations=2", "--set", "k=2",
            "--set", "groups_per_iteration=2", "--out", str(tmp_path), "--quiet"]  # fmt: skip
    assert train_cli.main(args) == 0
    assert [r["iteration"] for r in read_log(tmp_path / "log.jsonl")] == [0, 1]
    # rerun with more iterations: resumes after iteration 1 instead of starting over
    args[args.index("iterations=2")] = "iterations=3"
    assert train_cli.main(args) == 0
    assert [r["iteration"] for r in read_log(tmp_path / "log.jsonl")] == [0, 1, 2]
    # a changed setting that alters the run's meaning refuses to resume
    assert train_cli.main([*args, "--set", "sigma=0.5"]) == 2


def test_bad_config_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="unknown field 'bogus'"):
        rl_cli.build_config(None, ["bogus=1"], None)
    with pytest.raises(SystemExit, match="k and groups_per_iteration"):
        rl_cli.build_config(None, ["k=0"], None)
    with pytest.raises(SystemExit, match="bad value"):
        rl_cli.build_config(None, ["sigma=fast"], None)
    with pytest.raises(SystemExit, match="100x10 is not 640x360"):
        rl_cli.build_config(None, ["view=100x10"], None)
    with pytest.raises(SystemExit, match="anchor: expected"):
        rl_cli.build_config(None, ["anchor=teacher"], None)
    with pytest.raises(SystemExit, match="settings of the correction anchor"):
        rl_cli.build_config(None, ["anchor_overrides=keep_prior_path=true"], None)
    with pytest.raises(SystemExit, match="nope"):
        rl_cli.build_config(None, ["anchor=correction", "anchor_overrides=nope=1"], None)
    cfg_file = tmp_path / "rl.yaml"
    cfg_file.write_text("k: 2\nsigma: 0.05\nray: local\n")
    cfg = rl_cli.build_config(str(cfg_file), ["k=3"], str(tmp_path / "out"))
    assert (cfg.k, cfg.sigma, cfg.ray, cfg.out_dir) == (3, 0.05, "local", str(tmp_path / "out"))


def test_starts_from_several_families_and_grades():
    cfg = rl_cli.build_config(None, ["suite=rl,train-sides", "split=rl-train,train-sides",
                                     "difficulty=Hard,Medium"], None)  # fmt: skip
    _, specs, pool = rl_cli.build_run(cfg, progress=False)
    pool.close()
    assert {s.suite for s in specs} == {"rl-train", "train-sides"}
    assert {s.difficulty for s in specs} == {"Medium", "Hard"}
    from cosfly_sim.suites import load_suite

    expected = [e for e in load_suite("rl").split("rl-train") if e.difficulty != "Easy"]
    assert [s.episode_id for s in specs if s.suite == "rl-train"] == [
        e.episode_id for e in expected
    ]
    with pytest.raises(SystemExit, match="unknown grades"):
        rl_cli.build_config(None, ["difficulty=Hardest"], None)
    with pytest.raises(ValueError, match="of difficulty Easy"):
        rl_cli.build_run(rl_cli.build_config(None, ["split=nowhere", "difficulty=Easy"], None))
