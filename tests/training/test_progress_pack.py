"""A round's training progress packed into small files and rebuilt: every tensor, the
optimizer's settings and the sampler state come back exactly; a broken pack is named."""

from __future__ import annotations

import pytest
import torch
from cosfly_policy.training import progress_pack


def _progress(path):
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(64, 256), torch.nn.Linear(256, 8))
    opt = torch.optim.AdamW(model.parameters(), lr=3e-4, weight_decay=0.01)
    for _ in range(3):
        opt.zero_grad()
        model(torch.randn(4, 64)).square().mean().backward()
        opt.step()
    gen = torch.Generator().manual_seed(7)
    torch.randint(10, (5,), generator=gen)
    saved = {"key": '{"round": 1}', "step": 3, "elapsed": 12.5,
             "losses": [{"act": 0.25, "box": 0.0, "vis": 0.0}], "model": model.state_dict(),
             "opt": opt.state_dict(), "gen": gen.get_state()}  # fmt: skip
    torch.save(saved, path)
    return saved


def test_a_packed_progress_rebuilds_exactly_and_resumes_the_same_sampler(tmp_path):
    saved = _progress(tmp_path / "train-progress.pt")
    files = progress_pack.pack(tmp_path / "train-progress.pt", tmp_path / "packed", max_mb=0.07)
    assert all(f.stat().st_size <= 0.07e6 for f in files)
    assert len([f for f in files if f.name.startswith("model-")]) >= 2  # split, not one file
    back = progress_pack.unpack(tmp_path / "packed", tmp_path / "rebuilt.pt")
    again = torch.load(tmp_path / "rebuilt.pt", weights_only=True)
    for got in (back, again):
        assert {k: got[k] for k in ("key", "step", "elapsed", "losses")} == {
            k: saved[k] for k in ("key", "step", "elapsed", "losses")
        }
        for k, t in saved["model"].items():
            assert torch.equal(got["model"][k], t), k
        assert got["opt"]["param_groups"] == saved["opt"]["param_groups"]
        for i, state in saved["opt"]["state"].items():
            for name, t in state.items():
                assert torch.equal(got["opt"]["state"][i][name], t), (i, name)
        a, b = torch.Generator(), torch.Generator()
        a.set_state(saved["gen"])
        b.set_state(got["gen"])
        assert torch.equal(torch.rand(8, generator=a), torch.rand(8, generator=b))


def test_a_pack_with_a_missing_part_or_an_oversized_tensor_is_refused(tmp_path):
    _progress(tmp_path / "train-progress.pt")
    with pytest.raises(ValueError, match="above 0.01 MB"):  # one 64 kB weight cannot split
        progress_pack.pack(tmp_path / "train-progress.pt", tmp_path / "small", max_mb=0.01)
    assert not (tmp_path / "small").exists()  # refused before anything is written
    progress_pack.pack(tmp_path / "train-progress.pt", tmp_path / "packed", max_mb=0.07)
    next((tmp_path / "packed").glob("opt-state-*.safetensors")).unlink()
    with pytest.raises(ValueError, match="not a packed training progress"):
        progress_pack.unpack(tmp_path / "packed", tmp_path / "rebuilt.pt")
    assert not (tmp_path / "rebuilt.pt").exists()
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="unreadable training progress"):
        progress_pack.pack(tmp_path / "junk.pt", tmp_path / "junk")
