"""Broken CosFly-VLA checkpoints for the tracker's bad-checkpoint tests."""

from __future__ import annotations

import json
from pathlib import Path


def tiny_checkpoint(path: Path) -> Path:
    """A valid checkpoint of the tiny config, random weights (seeded)."""
    import torch
    from cosfly_policy.models.cosfly_vla.checkpoint import save_checkpoint
    from cosfly_policy.models.cosfly_vla.configuration import CosFlyVLAConfig
    from cosfly_policy.models.cosfly_vla.modeling import CosFlyVLA

    torch.set_num_threads(1)
    torch.manual_seed(0)
    return save_checkpoint(CosFlyVLA(CosFlyVLAConfig.tiny()), path, metadata={"stage": "test"})


def bad_checkpoint(case: str, tmp_path: Path) -> tuple[Path, str]:
    """(checkpoint path, text the load error must contain) for one broken case."""
    if case == "missing":
        return tmp_path / "no-such-checkpoint", "no such directory"
    path = tiny_checkpoint(tmp_path / f"ckpt-{case}")
    if case == "truncated":
        weights = path / "model.safetensors"
        weights.write_bytes(weights.read_bytes()[:4096])
        return path, "truncated or corrupt safetensors file"
    if case == "other-config":
        # The config of another model next to these weights: a wider backbone.
        doc = json.loads((path / "config.json").read_text())
        doc["config"]["backbone"]["tinyvl"]["hidden_size"] = 96
        (path / "config.json").write_text(json.dumps(doc))
        return path, "weight shapes differ"
    raise ValueError(case)
