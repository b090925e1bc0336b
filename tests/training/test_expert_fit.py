"""cosfly-train expert-fit: the action expert trained alone on a frozen backbone's encoding
of a cache, with whole episodes held out, saved as a checkpoint that serves what it learnt."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from cosfly_policy.models.cosfly_vla.checkpoint import load_checkpoint, save_checkpoint
from cosfly_policy.models.cosfly_vla.configuration import CosFlyVLAConfig
from cosfly_policy.models.cosfly_vla.modeling import CosFlyVLA
from cosfly_policy.policies.openvla_style import load_openvla_checkpoint
from cosfly_policy.training.dagger import SampleCache, write_shard
from cosfly_policy.training.expert_fit import (
    ExpertFitConfig,
    encode_cache,
    main,
    run,
    served_first_step,
)

torch.set_num_threads(1)
H, W = CosFlyVLAConfig().processing.frame_size


def _sample(rng: np.random.Generator, left: bool, config: CosFlyVLAConfig) -> dict:
    """A decision whose sideways label is the side of the frame that is bright."""
    frames = rng.integers(20, 60, (5, 3, H, W), dtype=np.uint8)
    if left:
        frames[-1, :, :, : W // 2] = 230
    else:
        frames[-1, :, :, W // 2 :] = 230
    chunk = np.zeros((config.action_expert.horizon, 4), np.float32)
    chunk[:, 1] = 0.4 if left else -0.4
    crop = config.processing.crop_size
    state_size = 14 + 6  # STATE_FEATURES and TARGET_FEATURES of the default processing
    return {
        "frames": frames, "crop": rng.integers(0, 255, (3, crop, crop), dtype=np.uint8),
        "crop_box": np.asarray([0.4, 0.4, 0.6, 0.6, 1.0], np.float32),
        "state": rng.normal(size=(5, state_size)).astype(np.float32) * 0.1,
        "chunk": chunk, "box": np.asarray([0.4, 0.4, 0.5, 0.6], np.float32),
        "box_valid": np.float32(1.0), "visible": np.float32(1.0),
    }  # fmt: skip


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("fit")
    config = CosFlyVLAConfig.tiny()
    config.processing.egocentric = config.processing.target_features = True
    config.processing.prior = "pursuit"
    torch.manual_seed(0)
    save_checkpoint(CosFlyVLA(config), root / "init", {"label_scale": 1.0, "flow_steps": 1})
    rng = np.random.default_rng(0)
    for e in range(6):  # episodes 0..5; held out every 5th: 0 and 5
        samples = [_sample(rng, bool(k % 2), config) for k in range(12)]
        write_shard(root / "cache" / "round-0" / f"shard-{e:03d}-toy-{e:04d}", samples,
                    ["follow the person"] * len(samples))  # fmt: skip
    return root


def test_the_direct_path_learns_a_side_on_held_out_episodes_and_the_checkpoint_serves_it(setup):
    cfg = ExpertFitConfig(init=str(setup / "init"), cache=str(setup / "cache"), direct_pool=10,
                          steps=300, held_out_every=5, lr=3e-3)  # fmt: skip
    report = run(cfg, setup / "out")
    assert report["train_decisions"] == 48 and report["held_out_decisions"] == 24
    assert report["held_out"]["left"]["r2"] > 0.8
    assert report["held_out"]["same_side"] == 1.0
    assert json.loads((setup / "out" / "expert_fit.json").read_text())["steps"] == 300

    init, fitted = load_checkpoint(setup / "init"), load_checkpoint(setup / "out")
    assert fitted.config.action_expert.direct_pool == 10
    assert fitted.metadata["stage"] == "expert-fit"
    frozen = {k: v for k, v in init.state_dict().items() if not k.startswith("action_expert.")}
    for name, value in frozen.items():
        torch.testing.assert_close(fitted.state_dict()[name], value)  # only the expert trains

    # the saved checkpoint answers through model.sample what the fit reported
    cache = SampleCache(setup / "cache")
    inputs, _ = cache.batch(list(range(6)))
    served = fitted.sample(inputs, steps=1, x0=fitted.flow_start(6, "mean")).chunk[:, 0]
    reported = served_first_step(fitted, encode_cache(fitted, SampleCache(setup / "cache")))[:6]
    np.testing.assert_allclose(served.numpy(), reported, atol=1e-5)


def test_the_token_head_fits_the_same_side_and_its_checkpoint_serves_it(setup, tmp_path):
    """The fair baseline: the OpenVLA-style decoder in the expert's place, on the same
    encoded decisions and direct features, written as a token-head checkpoint."""
    cfg = ExpertFitConfig(init=str(setup / "init"), cache=str(setup / "cache"), direct_pool=10,
                          steps=300, held_out_every=5, lr=3e-3, head="tokens")  # fmt: skip
    report = run(cfg, tmp_path / "tokens")
    assert report["head"] == "tokens" and report["label_scale"] == 1.0
    assert report["held_out"]["same_side"] == 1.0
    assert report["held_out"]["left"]["r2"] > 0.8

    init = load_checkpoint(setup / "init")
    model = load_openvla_checkpoint(tmp_path / "tokens")
    assert model.direct_pool == 10 and model.decoder.direct is not None
    assert (
        model.metadata["stage"] == "expert-fit" and model.metadata["flow_steps"] == 1
    )  # the init's
    for name, value in init.state_dict().items():
        if name.startswith(("backbone.", "connectors.", "box_head.", "vis_head.")):
            torch.testing.assert_close(model.state_dict()[name], value)  # only the head trains
    inputs, _ = SampleCache(setup / "cache").batch(list(range(6)))
    served = model.sample(inputs).chunk[:, 0, 1].numpy() * model.normaliser.scales[1]
    assert np.all(np.sign(served) == np.where(np.arange(6) % 2, 1, -1))  # left on odd rows
    with pytest.raises(ValueError, match="served greedily"):
        run(cfg, tmp_path / "t2", served={"residual_scale": 0.5})


def test_bad_requests_are_refused_with_their_reason(setup, tmp_path, capsys):
    base = dict(init=str(setup / "init"), cache=str(setup / "cache"), steps=2)
    with pytest.raises(ValueError, match="no episodes left"):
        run(ExpertFitConfig(**base, held_out_every=1), tmp_path / "a")
    with pytest.raises(ValueError, match="mean_anchor"):
        run(ExpertFitConfig(**base, mean_anchor=2.0), tmp_path / "b")
    encoded = tmp_path / "enc.pt"
    run(ExpertFitConfig(**base, direct_pool=0), tmp_path / "c", encoded)
    with pytest.raises(ValueError, match="another cache or direct path"):
        run(ExpertFitConfig(**base, direct_pool=10), tmp_path / "d", encoded)
    encoded.write_bytes(b"not a torch file")
    with pytest.raises(ValueError, match="not an encoded cache"):
        run(ExpertFitConfig(**base, direct_pool=0), tmp_path / "f", encoded)
    assert main(["--out", str(tmp_path / "e"), "--cache", str(setup / "cache")]) == 2
    assert "needs --init" in capsys.readouterr().err
    with pytest.raises(ValueError, match="through the direct path"):
        run(ExpertFitConfig(**base, direct_pool=0, scene_inputs=True), tmp_path / "g")
    with pytest.raises(ValueError, match="no wire records for scene inputs"):
        run(ExpertFitConfig(**base, direct_pool=10, scene_inputs=True), tmp_path / "h")
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path / "i"), "--init", base["init"], "--scene-inputs", "ture"])
    assert "expected true or false" in capsys.readouterr().err


def test_grey_jitter_moves_only_the_pooled_frame_within_its_range():
    from cosfly_policy.training.expert_fit import direct_batch

    direct = torch.linspace(-1, 1, 40).repeat(6, 1)  # 6 decisions, 30 pooled + 10 other columns
    pick = torch.tensor([0, 2, 5])
    gen = torch.Generator().manual_seed(0)
    assert torch.equal(direct_batch(direct, pick, 0.0, 30, gen), direct[pick])
    out = direct_batch(direct, pick, 0.5, 30, gen)
    assert torch.equal(out[:, 30:], direct[pick, 30:])  # the state rows are left alone
    # per decision one gain and one shift: the pooled columns stay an affine image of the input
    for row in out[:, :30]:
        gain, shift = torch.linalg.lstsq(torch.stack([direct[0, :30], torch.ones(30)], 1),
                                         row[:, None]).solution[:, 0]  # fmt: skip
        assert 0.5 <= float(gain) <= 1.5 and abs(float(shift)) <= 0.5
    assert not torch.equal(out[0, :30], out[1, :30])
