"""Per-episode figures from an assembled episode: drift detection and both plots render."""

from __future__ import annotations

import numpy as np
import pytest
from cosfly_eval.evaluator import evaluate_bags
from cosfly_eval.synth_bag import COLLISION, SynthEpisode, episode_messages, write_bag

from cosfly_eval import plots


def test_trajectory_and_timeline_plots(tmp_path):
    n = 60
    t = np.arange(n) * 0.5
    expert = np.stack([1.2 * np.arange(180) * 0.5, np.zeros(180), np.full(180, 20.0)], 1)
    uav = expert[:n].copy()
    uav[40:, 1] = 12.0  # drifts 12 m off the expert path from frame 40
    vis = np.ones(n, bool)
    vis[20:30] = False
    target = np.stack([1.2 * t, np.full(n, 28.0)], 1)
    ep = SynthEpisode(
        "seen-test-0042",
        vis,
        uav_xyz=uav,
        expert_xyz=expert,
        target_xy=target,
        steps=11,
        state=COLLISION,
    )
    write_bag(tmp_path / "bag", episode_messages(ep))
    ev = evaluate_bags([tmp_path / "bag"])
    (episode,), (result,) = ev.episodes, ev.results
    gap, drift = plots.drift_frames(episode, drift_m=10.0)
    assert np.flatnonzero(drift).tolist() == list(range(40, 60))
    assert gap[45] == pytest.approx(12.0)
    assert np.allclose(episode.target[:, :2], target)
    for fn, name in ((plots.trajectory_plot, "top.png"), (plots.visibility_timeline, "tl.png")):
        out = fn(episode, result, tmp_path / name)
        assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 10_000


def test_invalid_episode_has_nothing_to_plot(tmp_path):
    write_bag(
        tmp_path / "bag",
        episode_messages(SynthEpisode("x", np.ones(20, bool), planned_frames=20, state=None)),
    )
    ev = evaluate_bags([tmp_path / "bag"])
    with pytest.raises(ValueError, match="never ended"):
        plots.trajectory_plot(ev.episodes[0], ev.results[0], tmp_path / "x.png")
