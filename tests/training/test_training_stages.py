"""Every stage trains a tiny model and its checkpoint reloads; stage freezing; the DDP-exact
objective; 2-process DDP == 1 process; resume checks; the Qwen3.5 backbone through the CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from cosfly_policy.models.cosfly_vla.checkpoint import load_checkpoint
from cosfly_policy.models.cosfly_vla.configuration import CosFlyVLAConfig
from cosfly_policy.models.cosfly_vla.modeling import CosFlyVLA
from cosfly_policy.policies import make_policy
from cosfly_policy.policies.cosfly_vla_policy import CosFlyVLAPolicy
from cosfly_policy.policies.openvla_style import OpenVLAStyle, OpenVLAStyleConfig
from cosfly_policy.training import cli
from cosfly_policy.training.dataset import SampleDataset, read_jsonl, sample_window
from cosfly_policy.training.objective import sft_loss
from cosfly_policy.training.stages import BASELINE_STAGES, STAGE_CONFIGS, STAGES
from cosfly_policy.training.trainer import ConfigMismatch, run_stage

torch.set_num_threads(1)
TINY = dict(model="tiny", steps=2, batch_size=4, warmup_steps=1, ckpt_every=1)


def stage_config(stage: str, data: Path, out: Path, **kw):
    cfg = STAGE_CONFIGS[stage](data_dir=str(data), out_dir=str(out))
    for key, value in {**TINY, **kw}.items():
        setattr(cfg, key, value)
    return cfg


def _tensors(path: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(path).state_dict()


@pytest.fixture(scope="module")
def all_stages(data_root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("runs")
    for stage in (*STAGES, *BASELINE_STAGES):
        run_stage(stage, stage_config(stage, data_root, out), progress=False)
    return out


def test_every_stage_finishes_logs_and_its_checkpoint_reloads(all_stages, data_root):
    for stage in STAGES:
        d = all_stages / stage
        rows = [json.loads(x) for x in (d / "loss.jsonl").read_text().splitlines()]
        assert [r["step"] for r in rows] == [1, 2]
        assert all(np.isfinite(r["total"]) for r in rows)
        assert (d / "loss.png").stat().st_size > 0 and (d / "DONE").is_file()
        model = load_checkpoint(d / "checkpoint")
        assert model.config.loss.lm == (0.1 if stage == "cot" else 0.0)
    assert rows[-1]["lm"] > 0  # CoT trained the think tokens
    # The policy answers from the CoT checkpoint with and without a think block.
    rows, _ = read_jsonl(data_root / "samples" / "cot.jsonl", "cot")
    window = sample_window(data_root, rows[0])
    for think in (False, True):
        policy = CosFlyVLAPolicy(all_stages / "cot" / "checkpoint", think=think, max_think_tokens=8)
        pred = policy.predict(window)
        assert pred.is_finite() and ("think" in pred.extra) == think


def test_stages_train_what_they_should(all_stages):
    cpt, warm, nat = (
        _tensors(all_stages / s / "checkpoint") for s in ("cpt", "sft-warmup", "sft-natural")
    )
    torch.manual_seed(0)  # the stages' seed
    fresh = CosFlyVLA(CosFlyVLAConfig.tiny()).state_dict()
    changed = lambda a, b, k: not torch.equal(a[k], b[k])  # noqa: E731
    heads = [k for k in warm if k.startswith(("box_head.", "action_expert."))]
    # CPT trains the backbone (vision included), nothing else.
    assert changed(cpt, fresh, "backbone.frame_patch.weight")
    assert all(not changed(cpt, fresh, k) for k in heads)
    # Warm-up: the backbone stays frozen at the CPT weights, the heads train.
    backbone = [k for k in warm if k.startswith("backbone.") and k != "backbone.queries"]
    assert all(not changed(warm, cpt, k) for k in backbone)
    assert any(changed(warm, fresh, k) for k in heads)
    # Natural: the top blocks (top_blocks=2 = both of the tiny model's) train, the vision
    # embedding and the token embedding stay; CoT also trains the (tied) token embedding.
    assert changed(nat, warm, "backbone.blocks.1.attn.qkv.weight")
    assert not changed(nat, warm, "backbone.frame_patch.weight")
    assert not changed(nat, warm, "backbone.tok_emb.weight")
    cot = _tensors(all_stages / "cot" / "checkpoint")
    assert changed(cot, nat, "backbone.tok_emb.weight")


def test_the_openvla_style_stage_trains_its_decoder_on_the_cpt_backbone(all_stages, data_root):
    d = all_stages / "openvla-style"
    rows = [json.loads(x) for x in (d / "loss.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2] and all(np.isfinite(r["act"]) for r in rows)
    policy = make_policy("openvla-style", checkpoint=d / "checkpoint")
    trained = policy.model.state_dict()
    cpt = _tensors(all_stages / "cpt" / "checkpoint")
    torch.manual_seed(0)
    fresh = OpenVLAStyle(OpenVLAStyleConfig(vla=CosFlyVLAConfig.tiny())).state_dict()
    # The frozen vision embedding is the CPT one; the token decoder trained from its init.
    assert torch.equal(trained["backbone.frame_patch.weight"], cpt["backbone.frame_patch.weight"])
    assert not torch.equal(trained["backbone.frame_patch.weight"],
                           fresh["backbone.frame_patch.weight"])  # fmt: skip
    decoder = [k for k in trained if k.startswith("decoder.")]
    assert decoder and any(not torch.equal(trained[k], fresh[k]) for k in decoder)
    rows, _ = read_jsonl(data_root / "samples" / "sft.jsonl", "track")
    assert policy.predict(sample_window(data_root, rows[0])).is_finite()


def test_objective_equals_model_forward_with_the_same_noise(data_root):
    model = CosFlyVLA(CosFlyVLAConfig.tiny())
    model.config.loss.lm = 0.1
    data = SampleDataset(data_root, [data_root / "samples" / "cot.jsonl"], "cot", model.config)
    inputs, targets, _ = data.load(range(min(3, len(data))))
    g = torch.Generator().manual_seed(5)
    expected = model(inputs, targets, generator=g)
    g = torch.Generator().manual_seed(5)
    x0 = torch.randn(targets.chunk.shape, generator=g)
    t = torch.rand((targets.chunk.shape[0],), generator=g)
    got = sft_loss(model, inputs, targets, x0, t)
    for key in ("act", "box", "vis", "lm", "total"):
        assert torch.allclose(got[key], getattr(expected, key), atol=1e-5), key


def test_ddp_two_processes_give_the_same_loss_as_one(all_stages, data_root, tmp_path):
    """`cosfly-train all` under torchrun with 2 gloo ranks (the data stage is skipped: the
    samples exist) against the 1-process runs of the same configs, stage by stage."""
    two = tmp_path / "two"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    args = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
            "--master_port", str(29500 + os.getpid() % 1000), "-m", "cosfly_policy.training.cli",
            "all", "--data", str(data_root), "--out", str(two), "--quiet",
            *[f"--set={k}={v}" for k, v in TINY.items()]]  # fmt: skip
    proc = subprocess.run(args, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for stage in STAGES:
        a = [json.loads(x) for x in (all_stages / stage / "loss.jsonl").read_text().splitlines()]
        b = [json.loads(x) for x in (two / stage / "loss.jsonl").read_text().splitlines()]
        assert len(a) == len(b) == 2, stage
        for ra, rb in zip(a, b, strict=True):  # step 2 also checks the synchronised update
            for key in ("total", "act", "box", "vis", "lm"):
                if key in ra:
                    assert abs(ra[key] - rb[key]) < 1e-4 * max(1.0, abs(ra[key])), (stage, key)


def test_resuming_with_a_different_config_fails_naming_the_field(all_stages, data_root):
    cfg = stage_config("sft-hard", data_root, all_stages, lr=0.123)
    with pytest.raises(ConfigMismatch, match=r"lr: 0\.0003 vs 0\.123"):
        run_stage("sft-hard", cfg, progress=False)
    # The same config finds the finished stage and returns its checkpoint untouched.
    same = stage_config("sft-hard", data_root, all_stages)
    assert run_stage("sft-hard", same, progress=False) == all_stages / "sft-hard" / "checkpoint"


def test_an_interrupted_stage_resumes_from_its_last_checkpoint(data_root, tmp_path):
    cfg = stage_config("sft-warmup", data_root, tmp_path, steps=3)
    run_stage("sft-warmup", cfg, progress=False)
    d = tmp_path / "sft-warmup"
    (d / "DONE").unlink()
    state = torch.load(d / "state.pt", weights_only=True)
    state["step"] = 2  # as if it had died after step 2
    torch.save(state, d / "state.pt")
    run_stage("sft-warmup", cfg, progress=False)
    steps = [json.loads(x)["step"] for x in (d / "loss.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3]  # the row of the lost step 3 was replaced, not duplicated


def test_cli_config_layers_and_errors(tmp_path, capsys):
    yaml_file = tmp_path / "all.yaml"
    yaml_file.write_text("common:\n  batch_size: 8\nsft-hard:\n  lr: 0.01\n")
    args = cli.make_parser().parse_args(["all", "--config", str(yaml_file), "--set", "cot.steps=7",
                                         "--set", "seed=3"])  # fmt: skip
    hard, cot = cli.build_config("sft-hard", args), cli.build_config("cot", args)
    assert (hard.batch_size, hard.lr, hard.seed, cot.steps, cot.lambda_lm) == (8, 0.01, 3, 7, 0.1)
    assert cli.build_config("data", args).workers == 2
    bad = cli.make_parser().parse_args(["cpt", "--set", "stepz=3"])
    with pytest.raises(SystemExit, match="unknown field 'stepz'"):
        cli.build_config("cpt", bad)


def test_qwen_backbone_trains_one_step_through_the_cli(data_root, tmp_path):
    from cosfly_policy.models.cosfly_vla.qwen_tiny import write_tiny_qwen

    weights = write_tiny_qwen(tmp_path / "qwen")
    code = cli.main(["sft-natural", "--data", str(data_root), "--out", str(tmp_path / "runs"),
                     "--quiet", "--set", "model=tiny", "--set", "backbone=qwen3_5",
                     "--set", f"qwen_path={weights}", "--set", "steps=1", "--set", "batch_size=2",
                     "--set", "warmup_steps=1"])  # fmt: skip
    assert code == 0
    model = load_checkpoint(tmp_path / "runs" / "sft-natural" / "checkpoint")
    assert model.config.backbone.kind == "qwen3_5"
    row = json.loads((tmp_path / "runs" / "sft-natural" / "loss.jsonl").read_text())
    assert np.isfinite(row["total"])


def test_curriculum_draws_per_step_are_reproducible_and_follow_the_weights():
    from cosfly_policy.training.buckets import CurriculumSampler

    buckets = ["cruise"] * 50 + ["avoid_tight"] * 50 + ["long_occ"] * 10
    a, b = CurriculumSampler(buckets, seed=4), CurriculumSampler(buckets, seed=4)
    assert np.array_equal(a.sample_at(7, 64), b.sample_at(7, 64))
    assert not np.array_equal(a.sample_at(7, 64), a.sample_at(8, 64))
    draws = np.concatenate([a.sample_at(s, 500) for s in range(20)])
    labels = np.asarray(buckets)[draws]
    assert abs(np.mean(labels == "long_occ") - 0.15) < 0.02
    ratio = np.mean(labels == "avoid_tight") / np.mean(labels == "cruise")
    assert 2.6 < ratio < 3.4  # weights 3 : 1
