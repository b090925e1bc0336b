"""scripts/benchmark end to end: real bridge, tracker and recorder processes, then scoring."""

from __future__ import annotations

import json

import pytest

FRAMES = 20  # 3 executed decision steps


@pytest.fixture(scope="module")
def short_suite(tmp_path_factory):
    from cosfly_sim.env import TrackingEnv
    from cosfly_sim.generation import sample_spec
    from cosfly_sim.suites import SUITE_VERSION, Suite

    env = TrackingEnv(render=False)
    try:
        spec = sample_spec(env, "bench-test", "downtown", 0, 3, planned_frames=FRAMES)
    finally:
        env.close()
    path = tmp_path_factory.mktemp("suite") / "bench-test.json"
    Suite("bench-test", SUITE_VERSION, [spec]).save(path)
    return path, spec.episode_id


def test_benchmark_flies_records_scores_and_resumes(short_suite, tmp_path, capsys):
    from cosfly_eval import benchmark

    suite_path, episode_id = short_suite
    out = tmp_path / "run"
    argv = ["--suite", str(suite_path), "--policy", "expert", "--out", str(out), "--no-plots"]
    assert benchmark.main(argv) == 0

    report = json.loads((out / "report.json").read_text())
    (episode,) = report["episodes"]
    assert episode["episode_id"] == episode_id
    assert episode["valid"], episode["reason"]
    assert episode["frames"] == FRAMES and episode["steps"] == FRAMES // 5 - 1
    assert episode["collision"] is False
    # The expert flies its own reference path.
    assert episode["ade"] < 0.5
    assert (out / "report.md").read_text().count("expert") >= 1
    assert list((out / "seed-0" / "bags").rglob("metadata.yaml")), "no closed bag segment"

    # A second run finds the episode recorded and flies nothing.
    capsys.readouterr()
    assert benchmark.main(argv) == 0
    assert "1 episode(s) already recorded, skipped" in capsys.readouterr().out
    again = json.loads((out / "report.json").read_text())
    assert [e["episode_id"] for e in again["episodes"]] == [episode_id]


def test_benchmark_rejects_unknown_episode_ids(short_suite, tmp_path):
    from cosfly_eval import benchmark

    suite_path, _ = short_suite
    with pytest.raises(SystemExit, match="unknown episode id"):
        benchmark.main(
            ["--suite", str(suite_path), "--episode-ids", "nope", "--out", str(tmp_path)]
        )
