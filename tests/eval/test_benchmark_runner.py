"""scripts/benchmark end to end: real bridge, tracker and recorder processes, then scoring."""

from __future__ import annotations

import json

import pytest

FRAMES = 20  # 3 executed decision steps


def _suite(tmp_path_factory, seeds: tuple[int, ...]):
    from cosfly_sim.env import TrackingEnv
    from cosfly_sim.generation import sample_spec
    from cosfly_sim.suites import SUITE_VERSION, Suite

    env = TrackingEnv(render=False)
    try:
        specs = [sample_spec(env, "bench-test", "downtown", 0, s, planned_frames=FRAMES)
                 for s in seeds]  # fmt: skip
    finally:
        env.close()
    path = tmp_path_factory.mktemp("suite") / "bench-test.json"
    Suite("bench-test", SUITE_VERSION, specs).save(path)
    return path, [s.episode_id for s in specs]


@pytest.fixture(scope="module")
def short_suite(tmp_path_factory):
    path, (episode_id,) = _suite(tmp_path_factory, (3,))
    return path, episode_id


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


def test_runs_shard_round_robin_onto_distinct_domains(tmp_path):
    from cosfly_eval.benchmark import Run

    run = Run(0, [f"e{i}" for i in range(5)], tmp_path)
    shards = run.shards(2)
    assert [s.episode_ids for s in shards] == [["e0", "e2", "e4"], ["e1", "e3"]]
    assert len({s.domain for s in shards}) == 2
    assert all(1 <= int(s.domain) <= 200 for s in shards)
    assert shards[1].bags == tmp_path / "bags" / "worker-1"
    assert run.shards(1) == [run] and Run(0, ["e0"], tmp_path).shards(4)[0].shard == ""


def test_benchmark_spreads_episodes_over_ray_workers(tmp_path_factory, tmp_path):
    pytest.importorskip("ray")
    from cosfly_eval import benchmark

    suite_path, ids = _suite(tmp_path_factory, (3, 4))
    out = tmp_path / "run"
    argv = ["--suite", str(suite_path), "--policy", "expert", "--out", str(out), "--no-plots",
            "--workers", "2", "--ray", "local"]  # fmt: skip
    assert benchmark.main(argv) == 0
    report = json.loads((out / "report.json").read_text())
    assert sorted(e["episode_id"] for e in report["episodes"]) == sorted(ids)
    assert all(e["valid"] and e["frames"] == FRAMES for e in report["episodes"])
    # Each worker flew its own share (round robin) into its own folder.
    for i, episode_id in enumerate(ids):
        bags = out / "seed-0" / "bags" / f"worker-{i}"
        assert list(bags.glob(f"rec-*/{episode_id}/seg-*/metadata.yaml")), f"worker-{i}"
