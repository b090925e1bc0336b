"""Shared fixtures of the training tests: two short rendered expert rollouts (generated once
per session with two worker processes) and their JSONL samples."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch

FRAMES = 50  # windows need 40 future frames: 50 frames give 6 windows per trajectory


@pytest.fixture(scope="session")
def sim_env():
    from cosfly_sim.env import TrackingEnv

    env = TrackingEnv(render=True)
    yield env
    env.close()


@pytest.fixture(scope="session")
def specs(sim_env):
    from cosfly_sim.generation import sample_spec

    return [
        sample_spec(sim_env, "train", "downtown", 1, seed, planned_frames=FRAMES) for seed in (0, 1)
    ]


@pytest.fixture(scope="session")
def data_root(tmp_path_factory, specs) -> Path:
    torch.set_num_threads(1)
    from cosfly_policy.training.datagen import generate_trajectories
    from cosfly_policy.training.samples import SampleConfig, build_samples
    from cosfly_policy.training.stats import write_stats

    root = tmp_path_factory.mktemp("data")
    summary = generate_trajectories(specs, root, workers=2, progress=False)
    assert summary["generated"] == 2 and not summary["failed"], summary
    counts = build_samples(root, SampleConfig(cot_easy_every=2))
    write_stats(root, counts, {"generation": summary})
    return root


@pytest.fixture
def data_copy(data_root, tmp_path) -> Path:
    """A private copy to damage."""
    dest = tmp_path / "data"
    shutil.copytree(data_root, dest)
    return dest
