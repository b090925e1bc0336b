"""DAgger: the sample cache holds exactly what the model consumes; a round flies, labels,
caches and trains; resumes skip finished work and refuse a changed config."""

from __future__ import annotations

import json
from dataclasses import asdict, replace

import numpy as np
import pytest
import torch

FRAMES = 20  # 3 decision steps


@pytest.fixture(scope="module")
def short_suite(tmp_path_factory):
    from cosfly_sim.env import TrackingEnv
    from cosfly_sim.generation import sample_spec
    from cosfly_sim.suites import SUITE_VERSION, Suite

    env = TrackingEnv(render=False)
    try:
        specs = [sample_spec(env, "dagger-test", "downtown", 0, 4, planned_frames=FRAMES)]
    finally:
        env.close()
    path = tmp_path_factory.mktemp("suite") / "dagger-test.json"
    Suite("dagger-test", SUITE_VERSION, specs).save(path)
    return path, specs


def test_a_cached_sample_equals_process_window_on_live_frames(short_suite, tmp_path):
    from cosfly_policy.models.cosfly_vla.checkpoint import save_checkpoint
    from cosfly_policy.models.cosfly_vla.processing import (
        SCENE_FEATURES,
        make_targets,
        process_window,
        scene_features,
    )
    from cosfly_policy.policies.cosfly_vla_policy import CosFlyVLAPolicy
    from cosfly_policy.runner import ClosedLoopRunner
    from cosfly_policy.training.dagger import (
        DaggerConfig,
        SampleCache,
        init_model,
        raw_fields,
        to_cached,
        write_shard,
    )

    save_checkpoint(init_model("", DaggerConfig()), tmp_path / "ckpt")
    policy = CosFlyVLAPolicy(checkpoint=tmp_path / "ckpt", flow_source="mean")
    _, (spec,) = short_suite
    runner = ClosedLoopRunner(render=True)
    try:
        run = runner.fly(policy, spec, keep=True, label=True)
    finally:
        runner.close()
    cfg = policy.config
    live = []
    for d in run.decisions:
        prior = d.prediction.extra["prior"]
        live.append((process_window(d.window, cfg.processing, cfg.scales, prior), d))
    samples = [{**to_cached(i, make_targets(d.expert_chunk, d.truth_box, d.truth_visible)),
                **raw_fields(d, d.prediction.extra["prior"])} for i, d in live]  # fmt: skip
    write_shard(tmp_path / "cache" / "round-0" / "shard-000", samples, [spec.prompt] * len(live))
    cache = SampleCache(tmp_path / "cache")
    assert len(cache) == len(live) == run.metrics["steps"]
    inputs, targets = cache.batch(list(range(len(cache))))
    for k, (ref, d) in enumerate(live):
        # Pixels are stored as uint8: within half a grey level of the float path.
        assert (inputs.frames[k] - ref.frames[0]).abs().max() <= 0.5 / 255 + 1e-6
        assert torch.equal(inputs.crop[k], ref.crop[0])  # the crop is raw pixels
        assert torch.equal(inputs.state[k], ref.state[0])
        assert torch.equal(inputs.crop_box[k], ref.crop_box[0])
        assert targets.visible[k] == float(d.truth_visible)
    # The target features were filled in (the target is seen at the start).
    assert inputs.state[:, -1, -1].eq(1.0).all()
    # The scene readings (processing.scene_inputs) come back from the cached model view and
    # wire records as the live 640x360 frames gave them: the same sides, close fractions.
    scene = SampleCache(tmp_path / "cache", scene_inputs=True).batch([0, 1, 2])[0].scene
    for k, (_, d) in enumerate(live[:3]):
        want = scene_features(d.window.frames[-1], d.window.poses[-1], d.prediction.extra["prior"])
        assert want.abs().sum() > 0  # downtown shows sky and asphalt
        sides = [SCENE_FEATURES.index(n) for n in ("block_left", "open_left")]
        assert torch.equal(scene[k, sides], want[0, sides])
        assert (scene[k] - want[0]).abs().max() < 0.15


def test_a_corrupt_shard_is_named(tmp_path):
    from cosfly_policy.training.dagger import SampleCache

    shard = tmp_path / "round-0" / "shard-007-x"
    shard.mkdir(parents=True)
    (shard / "prompts.json").write_text("[]")
    with pytest.raises(ValueError, match="shard-007-x"):
        SampleCache(tmp_path)


def test_a_round_flies_trains_and_resumes(short_suite, tmp_path):
    from cosfly_policy.models.cosfly_vla.checkpoint import load_checkpoint
    from cosfly_policy.training.dagger import DaggerConfig, SampleCache, run

    suite_path, specs = short_suite
    cfg = DaggerConfig(suite=str(suite_path), rounds=1, episodes_per_round=1,
                       steps_per_round=3, batch_size=2, workers=1)  # fmt: skip
    out = tmp_path / "dagger"
    ckpt = run(cfg, out)
    done = json.loads((out / "round-0" / "done.json").read_text())
    assert done["samples"] == len(SampleCache(out)) == FRAMES // 5 - 1
    assert np.isfinite(done["act"]) and done["beta"] == cfg.beta0
    trained = load_checkpoint(ckpt)
    start = load_checkpoint(out / "round-init")
    moved = sum(float((a - b).detach().abs().sum()) for a, b in
                zip(trained.parameters(), start.parameters(), strict=True))  # fmt: skip
    assert moved > 0.0
    assert trained.metadata["stage"] == "dagger-0"
    # The wire records rebuild exactly the stored parameterisation, and another one
    # (map frame, no prior) differs: that is what the ablations retrain on.
    rows = list(range(done["samples"]))
    stored_in, stored_t = SampleCache(out).batch(rows)
    same_in, same_t = SampleCache(out, model_config=trained.config).batch(rows)
    assert torch.allclose(same_in.state, stored_in.state, atol=1e-6)
    assert torch.allclose(same_t.chunk, stored_t.chunk, atol=1e-5)
    plain = DaggerConfig(egocentric=False, prior="none").model_config(trained.config)
    other_in, other_t = SampleCache(out, model_config=plain).batch(rows)
    assert not torch.allclose(other_t.chunk, stored_t.chunk, atol=1e-3)
    assert other_in.state.shape == stored_in.state.shape
    # A resume finds the round done; a different config is refused.
    stamp = (out / "round-0" / "done.json").stat().st_mtime_ns
    assert run(cfg, out) == ckpt
    assert (out / "round-0" / "done.json").stat().st_mtime_ns == stamp
    # The export is served as asked and records the prior it was trained against.
    from cosfly_policy.training.dagger import main

    argv = ["--out", str(out), "--suite", str(suite_path), "--rounds", "1",
            "--episodes-per-round", "1", "--steps-per-round", "3", "--batch-size", "2",
            "--workers", "1", "--export", str(tmp_path / "served"), "--serve-residual-scale", "0",
            "--serve-flow-steps", "1"]  # fmt: skip
    assert main(argv) == 0
    served = load_checkpoint(tmp_path / "served")
    assert served.metadata["residual_scale"] == 0.0 and served.metadata["stage"] == "dagger-0"
    assert served.metadata["flow_steps"] == 1
    assert main([*argv[:-1], "0"]) == 2
    assert served.metadata["prior_config"]["standoff_m"] == 14.0
    # More rounds extend the finished run: round 0 is kept, round 1 trains from it (this
    # one-episode suite has no episode left to fly, so on the same cache).
    extended = run(replace(cfg, rounds=2), out)
    assert extended == out / "round-1" / "checkpoint"
    assert (out / "round-0" / "done.json").stat().st_mtime_ns == stamp
    round1 = json.loads((out / "round-1" / "done.json").read_text())
    assert round1["round"] == 1 and round1["samples"] == done["samples"]
    assert load_checkpoint(extended).metadata["stage"] == "dagger-1"
    cfg.lr = 1.0
    with pytest.raises(ValueError, match="different config"):
        run(cfg, out)
    # A retrain with scaled residual labels and the action loss alone: the box head gets no
    # gradient (no weight decay here), the loss weights come back, and the checkpoint's
    # normaliser decodes the scaled labels to the same wire chunk.
    from cosfly_policy.models.cosfly_vla.processing import chunk_to_wire
    from cosfly_policy.training.dagger import base_normaliser, init_model, retrain

    scaled = DaggerConfig(suite=str(suite_path), rounds=1, steps_per_round=2, batch_size=2,
                          weight_decay=0.0, label_scale=4.0, action_loss_only=True,
                          teacher="scene")  # fmt: skip
    model = load_checkpoint(retrain(scaled, out, tmp_path / "scaled"))
    fresh = init_model("", scaled)
    assert model.metadata["label_scale"] == 4.0 and model.metadata["action_loss_only"]
    # The labels are the cache's (its run's teacher), whatever the retrain's --teacher says.
    assert model.metadata["teacher"] == cfg.teacher == "expert"
    assert model.config.loss.box == fresh.config.loss.box > 0.0
    for a, b in zip(model.box_head.parameters(), fresh.box_head.parameters(), strict=True):
        assert torch.equal(a, b)
    pairs = zip(model.action_expert.parameters(), fresh.action_expert.parameters(), strict=True)
    assert not all(torch.equal(a, b) for a, b in pairs)
    label = stored_t.chunk[0]
    pose = np.zeros(4)
    wire = chunk_to_wire(label, pose, model.config.processing, None, base_normaliser(model.config))
    again = chunk_to_wire(4.0 * label, pose, model.config.processing, None, model.normaliser)
    assert np.allclose(wire, again, atol=1e-5)
    with pytest.raises(ValueError, match="label_scale"):
        init_model("", DaggerConfig(label_scale=0.0))
    # Several runs' caches train together (--cache-from A,B); a folder without shards is
    # refused by name.
    assert len(SampleCache([out, out])) == 2 * done["samples"]
    with pytest.raises(ValueError, match="no cached decisions .*empty"):
        retrain(scaled, [tmp_path / "empty"], tmp_path / "none")
    # The fair baseline: the OpenVLA-style token head retrained on the same decisions over
    # the same init, reading the same prior; a decoder that answers the bin nearest zero
    # flies the prior's chunk, step by step.
    from cosfly_policy.policies import make_policy
    from cosfly_policy.policies.pursuit import PursuitPolicy
    from cosfly_policy.runner import ClosedLoopRunner

    tokens = DaggerConfig(suite=str(suite_path), rounds=1, steps_per_round=2, batch_size=2,
                          head="tokens")  # fmt: skip
    first = retrain(tokens, out, tmp_path / "tokens")
    policy = make_policy("openvla-style", checkpoint=first)
    assert policy.model.config.vla.processing == init_model("", tokens).config.processing
    assert policy.model.metadata["head"] == "tokens" and policy.prior is not None
    # A second stage from the token checkpoint keeps its decoder (a new one would start
    # from a fresh init) and trains it further; one with another parameterisation is refused.
    from cosfly_policy.policies.openvla_style import load_openvla_checkpoint

    more = DaggerConfig(**{**asdict(tokens), "init_from": str(first), "lr": 1e-9})
    later = load_openvla_checkpoint(retrain(more, out, tmp_path / "tokens-more"))
    before = policy.model.decoder.state_dict()
    for name, weight in later.decoder.state_dict().items():
        assert torch.allclose(weight, before[name], atol=1e-6), name
    with pytest.raises(ValueError, match="processing differs"):
        retrain(DaggerConfig(**{**asdict(more), "egocentric": False}), out, tmp_path / "x")
    zero_bin = int(policy.model.tokenizer.to_bins(torch.zeros(1)))
    torch.nn.init.zeros_(policy.model.decoder.out.weight)
    with torch.no_grad():
        policy.model.decoder.out.bias.zero_()[zero_bin] = 10.0
    spec = specs[0]
    runner = ClosedLoopRunner(render=True)
    try:
        flown = runner.fly(policy, spec, keep=True)
        prior = runner.fly(PursuitPolicy(), spec, keep=True)
    finally:
        runner.close()
    assert len(flown.decisions) == len(prior.decisions) > 0
    for a, b in zip(flown.decisions, prior.decisions, strict=True):
        assert np.allclose(a.prediction.chunk, b.prediction.chunk, atol=0.05)
    with pytest.raises(ValueError, match="label_scale 1"):
        retrain(DaggerConfig(head="tokens", label_scale=4.0), out, tmp_path / "bad")
    with pytest.raises(ValueError, match="retrain on cached decisions only"):
        run(DaggerConfig(head="tokens"), tmp_path / "no-flights")


def test_a_round_given_its_checkpoint_replays_the_same_flights_without_training(
    short_suite, tmp_path
):
    """A run's round checkpoints copied into an empty folder rebuild its cache: the same
    flights (every cached array equal) and the given weights kept, not retrained. That is
    how a later machine gets a run's decisions back from committed checkpoints alone."""
    from cosfly_policy.models.cosfly_vla.checkpoint import copy_checkpoint
    from cosfly_policy.training.cache_digest import differing_rounds, run_digest
    from cosfly_policy.training.dagger import DaggerConfig, run

    suite_path, _ = short_suite
    cfg = DaggerConfig(suite=str(suite_path), rounds=1, episodes_per_round=1,
                       steps_per_round=3, batch_size=2, workers=1)  # fmt: skip
    first, replay = tmp_path / "first", tmp_path / "replay"
    run(cfg, first)
    given = copy_checkpoint(first / "round-0" / "checkpoint", replay / "round-0" / "checkpoint")
    stamp = (given / "model.safetensors").stat().st_mtime_ns
    assert run(cfg, replay) == given
    assert (given / "model.safetensors").stat().st_mtime_ns == stamp
    done = json.loads((replay / "round-0" / "done.json").read_text())
    assert done["retrained"] is False
    assert done["samples"] == json.loads((first / "round-0" / "done.json").read_text())["samples"]
    # Every cached file equal, by the digest a later machine checks its replay against.
    committed = run_digest(first)
    assert committed["round-0"]["samples"] == done["samples"] > 0
    assert differing_rounds(run_digest(replay), committed) == []
    chunk = next((replay / "round-0").glob("shard-*/chunk.npy"))
    np.save(chunk, np.load(chunk) + 1)
    assert differing_rounds(run_digest(replay), committed) == ["round-0"]


def test_a_killed_round_resumes_its_training_where_it_stopped(short_suite, tmp_path, monkeypatch):
    """Step checkpoints: a round stopped between saves, rerun, ends with the weights of an
    uninterrupted run, also when its progress was packed into small files and rebuilt;
    progress saved under another config is refused by name."""
    import cosfly_policy.training.dagger as dagger
    from cosfly_policy.training import progress_pack

    suite_path, _ = short_suite
    flights = dagger.DaggerConfig(suite=str(suite_path), rounds=1, episodes_per_round=1,
                                  steps_per_round=0, batch_size=2, workers=1)  # fmt: skip
    out = tmp_path / "dagger"
    dagger.run(flights, out)
    cache = dagger.SampleCache(out)
    cfg = replace(flights, steps_per_round=5)
    start = out / "round-init"
    whole = dagger.load_checkpoint(start)
    whole_stats = dagger.train_round(whole, cache, cfg, 1)

    monkeypatch.setattr(dagger, "SAVE_EVERY", 2)
    progress = tmp_path / "train-progress.pt"
    batches = cache.batch

    def killed_at_step_3(rows):
        if killed_at_step_3.calls == 3:
            raise KeyboardInterrupt  # the process dies after the save at step 2
        killed_at_step_3.calls += 1
        return batches(rows)

    killed_at_step_3.calls = 0
    monkeypatch.setattr(cache, "batch", killed_at_step_3)
    with pytest.raises(KeyboardInterrupt):
        dagger.train_round(dagger.load_checkpoint(start), cache, cfg, 1, progress)
    assert progress.exists()
    # Carried to another machine as small files (a session's end) and rebuilt there.
    packed = progress_pack.pack(progress, tmp_path / "packed", max_mb=4)
    assert len(packed) > 6 and all(f.stat().st_size <= 4e6 for f in packed)
    progress.unlink()
    progress_pack.unpack(tmp_path / "packed", progress)
    monkeypatch.setattr(cache, "batch", batches)
    with pytest.raises(ValueError, match="train-progress.pt.*different config"):
        dagger.train_round(dagger.load_checkpoint(start), cache, replace(cfg, lr=1e-3), 1, progress)
    resumed = dagger.load_checkpoint(start)
    stats = dagger.train_round(resumed, cache, cfg, 1, progress)
    for key in ("act", "box", "vis"):  # the loss tail came back with the weights
        assert stats[key] == pytest.approx(whole_stats[key], rel=1e-5)
    for (name, a), b in zip(whole.state_dict().items(), resumed.state_dict().values(), strict=True):
        assert torch.allclose(a, b, atol=1e-6), name
    untouched = dagger.load_checkpoint(start).state_dict()
    assert not all(torch.equal(a, untouched[k]) for k, a in resumed.state_dict().items())
    progress.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="unreadable training progress"):
        dagger.train_round(dagger.load_checkpoint(start), cache, cfg, 1, progress)


def test_a_crop_frame_start_keeps_its_box_frame_through_a_checkpoint(tmp_path):
    """--box-frame crop on a checkpoint trained in the image frame: same weights, the new
    frame in the config, and a saved checkpoint rebuilds its head in that frame (a head
    that forgot it would answer image coordinates from crop-relative weights)."""
    from cosfly_policy.models.cosfly_vla.checkpoint import load_checkpoint, save_checkpoint
    from cosfly_policy.training.dagger import DaggerConfig, init_model, run

    image = init_model("", DaggerConfig())
    crop = init_model("", DaggerConfig(box_frame="crop"))
    assert image.box_head.frame == "image" and crop.box_head.frame == "crop"
    assert torch.equal(image.box_head.mlp[-1].weight, crop.box_head.mlp[-1].weight)
    save_checkpoint(crop, tmp_path / "crop", {})
    loaded = load_checkpoint(tmp_path / "crop")
    assert loaded.config.heads.box_frame == "crop" and loaded.box_head.frame == "crop"
    z = torch.randn(2, 3, loaded.config.connector.out_size)
    crop_box = torch.tensor([[0.1, 0.1, 0.25, 0.37, 1.0], [0.7, 0.6, 0.85, 0.87, 1.0]])
    assert not torch.allclose(loaded.box_head(z, crop_box), image.box_head(z, crop_box))
    with pytest.raises(ValueError, match="history"):
        run(DaggerConfig(history="oracle"), tmp_path / "bad")


def test_a_round_on_the_model_view_caches_what_the_live_frames_give(short_suite, tmp_path):
    from cosfly_policy.training.dagger import DaggerConfig, SampleCache, run

    suite_path, _ = short_suite
    # The teacher flies every step, so both rounds visit the same states.
    caches = {}
    for view in ("", "160x90"):
        cfg = DaggerConfig(suite=str(suite_path), rounds=1, episodes_per_round=1, beta0=1.0,
                           steps_per_round=1, batch_size=2, workers=1, view=view)  # fmt: skip
        run(cfg, tmp_path / (view or "live"))
        cache = SampleCache(tmp_path / (view or "live"))
        caches[view] = cache.batch(list(range(len(cache))))
    (live_in, live_t), (view_in, view_t) = caches[""], caches["160x90"]
    assert torch.equal(view_in.state, live_in.state) and torch.equal(view_t.chunk, live_t.chunk)
    assert torch.equal(view_in.crop_box, live_in.crop_box)
    # The crop is rendered on its own, pixel for pixel but for the rasteriser's edge ties.
    assert float(((view_in.crop - live_in.crop).abs() > 1.5 / 255).float().mean()) < 1e-3
    assert 0.0 < float((view_in.frames - live_in.frames).abs().mean()) < 0.05
    with pytest.raises(ValueError, match="view: 100x50"):
        run(DaggerConfig(suite=str(suite_path), view="100x50"), tmp_path / "bad")
    with pytest.raises(ValueError, match="fly_flow_steps"):
        run(DaggerConfig(suite=str(suite_path), fly_flow_steps=-1), tmp_path / "bad")


def test_a_round_flies_the_share_of_the_residual_it_is_given(short_suite, tmp_path):
    """fly_residual_scale 0 flies the prior alone, whatever the weights answer; 1 flies the
    residual too. A run's init starts from its prior (a zero residual), so round 1, after
    round 0's training, is where the scales part."""
    from cosfly_policy.policies.pursuit import PursuitPolicy
    from cosfly_policy.runner import ClosedLoopRunner
    from cosfly_policy.training.dagger import DaggerConfig, run
    from cosfly_sim.suites import SUITE_VERSION, Suite

    _, (spec,) = short_suite
    specs = [spec, replace(spec, episode_id=spec.episode_id + "-again")]
    suite_path = tmp_path / "two.json"
    Suite("two", SUITE_VERSION, specs).save(suite_path)
    flown = {}
    for scale, steps in ((0.0, 0), (1.0, 0), (1.0, 1)):
        cfg = DaggerConfig(suite=str(suite_path), rounds=2, episodes_per_round=1, beta0=0.0,
                           steps_per_round=2, batch_size=2, lr=0.05, workers=1,
                           fly_residual_scale=scale, fly_flow_steps=steps)  # fmt: skip
        run(cfg, tmp_path / f"scale-{scale}-steps-{steps}")
        for r in range(2):
            (shard,) = (tmp_path / f"scale-{scale}-steps-{steps}" / f"round-{r}").glob("shard-*")
            poses = np.load(shard / "raw_poses.npy")[:, -1]
            flown[scale, steps, r] = shard.name.endswith("-again"), poses
    runner = ClosedLoopRunner(render=True)
    prior = {}
    try:
        for s in specs:
            flight = runner.fly(PursuitPolicy(cfg.prior_config()), s, keep=True)
            poses = np.stack([d.window.poses[-1] for d in flight.decisions])
            prior[s.episode_id.endswith("-again")] = poses
    finally:
        runner.close()
    for again, poses in (flown[0.0, 0, 0], flown[0.0, 0, 1], flown[1.0, 0, 0], flown[1.0, 1, 0]):
        assert poses.shape == prior[again].shape and len(poses) > 1
        assert np.allclose(poses, prior[again], atol=1e-4)
    again, poses = flown[1.0, 0, 1]  # the residual moved the second decision's pose
    assert not np.allclose(poses[1], prior[again][1], atol=1e-2)
    # The same trained round flown with one flow step goes elsewhere than with eight.
    one_again, one_step = flown[1.0, 1, 1]
    assert one_again == again and not np.allclose(one_step[1:], poses[1:], atol=1e-3)


def test_keep_residual_starts_from_the_inits_residual_of_the_same_layout():
    from cosfly_policy.models.cosfly_vla.checkpoint import load_checkpoint
    from cosfly_policy.policies import default_checkpoint
    from cosfly_policy.training.dagger import DaggerConfig, init_model

    shipped_path = str(default_checkpoint("cosfly-vla"))
    shipped = load_checkpoint(shipped_path).action_expert.out.weight
    assert shipped.abs().sum() > 0
    kept = init_model(shipped_path, DaggerConfig(keep_residual=True, label_scale=4.0))
    assert torch.equal(kept.action_expert.out.weight, shipped)
    zeroed = init_model(shipped_path, DaggerConfig(label_scale=4.0))
    assert not zeroed.action_expert.out.weight.any()
    with pytest.raises(ValueError, match="another processing or action expert config"):
        init_model(
            shipped_path, DaggerConfig(keep_residual=True, label_scale=4.0, egocentric=False)
        )
    # the direct path: added on request (at zero), kept by default, and a kept residual
    # cannot change it
    direct = init_model(shipped_path, DaggerConfig(label_scale=4.0, direct_pool=10))
    assert direct.action_expert.direct is not None
    assert not direct.action_expert.direct[2].weight.any()
    assert torch.equal(direct.action_expert.pool_proj.weight,
                       load_checkpoint(shipped_path).action_expert.pool_proj.weight)  # fmt: skip
    assert init_model(shipped_path, DaggerConfig(label_scale=4.0)).action_expert.direct is None
    with pytest.raises(ValueError, match="action expert config"):
        init_model(shipped_path, DaggerConfig(keep_residual=True, label_scale=4.0, direct_pool=10))
    with pytest.raises(ValueError, match="label_scale 4.0, this run has 1.0"):
        init_model(shipped_path, DaggerConfig(keep_residual=True))


def test_a_cache_relabelled_offline_gets_the_teachers_answers_without_flying(short_suite, tmp_path):
    """relabel.py: with the run's own teacher settings every stored label comes back (the
    scene is put back as it was at each decision); with other settings the labels are that
    teacher's and the model-space chunks follow them; a run it cannot relabel is refused."""
    from cosfly_policy.models.cosfly_vla.checkpoint import read_checkpoint_config
    from cosfly_policy.training.dagger import DaggerConfig, SampleCache, run
    from cosfly_policy.training.relabel import relabel

    suite_path, _ = short_suite
    cfg = DaggerConfig(suite=str(suite_path), rounds=1, episodes_per_round=1, steps_per_round=1,
                       batch_size=2, workers=1, teacher="correction", view="160x90")  # fmt: skip
    src = tmp_path / "run"
    run(cfg, src)
    stored = SampleCache(src)
    n = len(stored)
    assert n > 0

    same = relabel(src, tmp_path / "same", [])
    assert same == {"shards": 1, "decisions": n, "changed": 0, "kept": 0}
    again = SampleCache(tmp_path / "same")
    for key in ("raw_expert", "chunk", "frames", "raw_prior"):
        np.testing.assert_array_equal(again.shards[0][0][key], stored.shards[0][0][key])
    assert relabel(src, tmp_path / "same", []) == same  # finished shards are skipped

    # No offset below 1 m of altitude is clear, so this teacher answers the prior's chunk.
    low = relabel(src, tmp_path / "low", ["max_altitude=1.0"])
    assert low["kept"] == 0
    arrays = SampleCache(tmp_path / "low").shards[0][0]
    np.testing.assert_allclose(arrays["raw_expert"], arrays["raw_prior"], atol=1e-5)
    moved = ~np.isclose(stored.shards[0][0]["raw_expert"], arrays["raw_prior"], atol=1e-4)
    assert low["changed"] == int(moved.any(axis=(1, 2)).sum())
    # A teacher paid to move (a negative price per metre of offset) moves every decision
    # it can; the stored chunk is what a retrain rebuilds from the new wire labels.
    far = relabel(src, tmp_path / "far", ["w_offset=-1.0"])
    assert far["changed"] > 0 and far["kept"] == 0
    config = read_checkpoint_config(src / "round-init")[0]
    arrays = SampleCache(tmp_path / "far").shards[0][0]
    rebuilt = SampleCache(tmp_path / "far", model_config=config).batch(list(range(n)))[1]
    np.testing.assert_allclose(rebuilt.chunk.numpy(), arrays["chunk"], atol=1e-5)
    assert not np.allclose(arrays["chunk"], stored.shards[0][0]["chunk"])
    # Worker processes, each with its own simulator, give the same labels.
    assert relabel(src, tmp_path / "far-2", ["w_offset=-1.0"], workers=2) == far
    parallel = SampleCache(tmp_path / "far-2").shards[0][0]
    for key in ("raw_expert", "chunk"):
        np.testing.assert_array_equal(parallel[key], arrays[key])
    assert (
        json.loads((tmp_path / "low" / "dagger_config.json").read_text())["teacher_overrides"]
        == "max_altitude=1.0"
    )

    # A relabelled run is relabelled from its own settings: asked again with them, nothing moves.
    assert relabel(tmp_path / "far", tmp_path / "far-again", [])["changed"] == 0
    with pytest.raises(ValueError, match="relabelled with"):
        relabel(src, tmp_path / "low", ["clearance_m=0.5"])
    with pytest.raises(ValueError, match="CorrectionConfig field"):
        relabel(src, tmp_path / "bad", ["no_such_field=1"])
    expert_run = tmp_path / "expert"
    run(replace(cfg, teacher="expert"), expert_run)
    with pytest.raises(ValueError, match="not the correction teacher"):
        relabel(expert_run, tmp_path / "bad2", [])


def test_a_round_flown_with_teacher_settings_labels_what_that_teacher_answers(
    short_suite, tmp_path
):
    """--teacher-overrides: the rounds' correction teacher has those settings. With no
    mixing (beta0 0) the states are the student's either way, so its labels are what a
    relabel with the same settings gives the default teacher's run; a relabel of it reads
    its settings back, and a retrain records them; a bad field or another teacher is
    refused before any flight."""
    from cosfly_policy.models.cosfly_vla.checkpoint import load_checkpoint
    from cosfly_policy.training.dagger import DaggerConfig, SampleCache, retrain, run
    from cosfly_policy.training.relabel import relabel

    suite_path, _ = short_suite
    cfg = DaggerConfig(suite=str(suite_path), rounds=1, episodes_per_round=1, steps_per_round=1,
                       batch_size=2, workers=1, teacher="correction", view="160x90",
                       beta0=0.0)  # fmt: skip
    run(cfg, tmp_path / "default")
    relabel(tmp_path / "default", tmp_path / "default-far", ["w_offset=-1.0"])
    run(replace(cfg, teacher_overrides="w_offset=-1.0"), tmp_path / "far")
    default = SampleCache(tmp_path / "default").shards[0][0]["raw_expert"]
    relabelled = SampleCache(tmp_path / "default-far").shards[0][0]["raw_expert"]
    flown = SampleCache(tmp_path / "far").shards[0][0]["raw_expert"]
    assert not np.allclose(flown, default)
    np.testing.assert_allclose(flown, relabelled, atol=1e-5)
    assert relabel(tmp_path / "far", tmp_path / "far-again", [])["changed"] == 0
    # A retrain on that cache records who labelled it, whatever its own flags say.
    refit = retrain(replace(cfg, teacher="expert"), [tmp_path / "far"], tmp_path / "refit")
    labelled = load_checkpoint(refit).metadata
    assert (labelled["teacher"], labelled["teacher_overrides"]) == ("correction", "w_offset=-1.0")
    with pytest.raises(ValueError, match="CorrectionConfig field"):
        run(replace(cfg, teacher_overrides="lateral_m=1;no_such_field=1"), tmp_path / "bad")
    with pytest.raises(ValueError, match="the correction teacher's"):
        run(replace(cfg, teacher="expert", teacher_overrides="w_offset=-1.0"), tmp_path / "bad2")
    assert not (tmp_path / "bad").exists() and not (tmp_path / "bad2").exists()


def test_a_mean_anchored_batch_trains_its_share_at_the_served_point(tmp_path):
    """mean_anchor: that share of a batch gets x0 = 0 and t = 0, where the flow loss is the
    squared error of the one-step answer from zero (what the shipped checkpoint serves);
    the rest keeps unit noise and uniform time; 0 leaves the draws to the model."""
    from cosfly_policy.models.cosfly_vla.action_expert import euler_sample
    from cosfly_policy.models.cosfly_vla.losses import flow_matching_loss
    from cosfly_policy.training.dagger import DaggerConfig, anchored_flow, retrain, run

    chunk = torch.randn(256, 10, 4, generator=torch.Generator().manual_seed(1))
    flow = anchored_flow(0.25, chunk, torch.Generator().manual_seed(0))
    at_mean = flow["t"] == 0
    assert 40 < int(at_mean.sum()) < 90
    assert not flow["x0"][at_mean].any() and flow["x0"][~at_mean].std() > 0.9
    assert anchored_flow(0.0, chunk, torch.Generator()) == {}

    weight = torch.randn(4, 4, generator=torch.Generator().manual_seed(2))

    def velocity(x, t):
        return x @ weight + t.view(-1, 1, 1) + 0.5

    zeros = torch.zeros_like(chunk)
    loss = flow_matching_loss(velocity, chunk, x0=zeros, t=torch.zeros(len(chunk)))
    served = euler_sample(velocity, zeros, steps=1)
    torch.testing.assert_close(loss, (served - chunk).pow(2).flatten(1).mean(1))

    with pytest.raises(ValueError, match="mean_anchor"):
        run(DaggerConfig(mean_anchor=1.5), tmp_path / "bad")
    with pytest.raises(ValueError, match="mean_anchor"):
        retrain(DaggerConfig(head="tokens", mean_anchor=0.5), tmp_path, tmp_path / "bad2")


def test_a_collection_with_a_round_offset_flies_the_episodes_earlier_rounds_did_not():
    from cosfly_policy.training.dagger import DaggerConfig, round_episodes

    specs = list(range(10))  # stand-ins for EpisodeSpecs: only their order matters
    cfg = DaggerConfig(episodes_per_round=4, seed=3)
    first, second = round_episodes(specs, cfg, 0), round_episodes(specs, cfg, 1)
    assert len(first) == len(second) == 4 and not set(first) & set(second)
    assert first == sorted(first)  # flown in suite order
    later = replace(cfg, round_offset=1)
    assert round_episodes(specs, later, 0) == second  # a second run over the same suites
    assert round_episodes(specs, later, 1) == [e for e in specs if e not in first + second]
    assert round_episodes(specs, later, 2) == []  # run out: the round trains on its cache
