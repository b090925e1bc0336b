"""The in-process runner scores an episode exactly as the ROS benchmark does.

Both fly the same short episodes with the same deterministic policy: once through the real
graph (bridge, tracker and recorder processes, lockstep, scored from the bags) and once
in-process (runner.py). Their closed-loop metrics must agree."""

from __future__ import annotations

import json

import numpy as np
import pytest

FRAMES = 20  # 3 executed decision steps


@pytest.fixture(scope="module")
def short_suite(tmp_path_factory):
    from cosfly_sim.env import TrackingEnv
    from cosfly_sim.generation import sample_spec
    from cosfly_sim.suites import SUITE_VERSION, Suite

    env = TrackingEnv(render=False)
    try:
        specs = [sample_spec(env, "loop-test", "downtown", 0, s, planned_frames=FRAMES)
                 for s in (3, 5)]  # fmt: skip
    finally:
        env.close()
    path = tmp_path_factory.mktemp("suite") / "loop-test.json"
    Suite("loop-test", SUITE_VERSION, specs).save(path)
    return path, specs


@pytest.mark.parametrize("policy", ["pursuit", "servo"])
def test_in_process_metrics_match_the_ros_benchmark(short_suite, tmp_path, policy):
    from cosfly_policy.policies import make_policy
    from cosfly_policy.runner import ClosedLoopRunner

    from cosfly_eval import benchmark

    suite_path, specs = short_suite
    out = tmp_path / "run"
    argv = ["--suite", str(suite_path), "--policy", policy, "--out", str(out), "--no-plots"]
    assert benchmark.main(argv) == 0
    ros = {e["episode_id"]: e for e in json.loads((out / "report.json").read_text())["episodes"]}

    runner = ClosedLoopRunner(render=True)
    try:
        local = {s.episode_id: runner.fly(make_policy(policy), s).metrics for s in specs}
    finally:
        runner.close()
    assert set(ros) == set(local)
    for eid, mine in local.items():
        theirs = ros[eid]
        assert theirs["valid"], theirs["reason"]
        for key in ("sr", "collision", "atf", "frames", "steps"):
            assert mine[key] == theirs[key], (eid, key, mine[key], theirs[key])
        for key in ("tcr", "ade", "derr", "occ_rate"):
            assert mine[key] == pytest.approx(theirs[key], abs=1e-3), (eid, key)


def test_a_failing_policy_is_held_and_counted(short_suite):
    from cosfly_policy.interface import Prediction
    from cosfly_policy.runner import ClosedLoopRunner

    class Broken:
        name = "broken"

        def reset(self):
            self.calls = 0

        def predict(self, window):
            self.calls += 1
            if self.calls == 1:
                raise RuntimeError("boom")
            return Prediction(np.zeros(4), 0.5, np.full((8, 4), np.nan))

    _, specs = short_suite
    runner = ClosedLoopRunner(render=False)
    try:
        run = runner.fly(Broken(), specs[0], keep=True, label=True)
    finally:
        runner.close()
    assert run.holds == len(run.decisions) == run.metrics["steps"]
    assert all(np.all(d.executed == 0) for d in run.decisions)
    assert all(d.expert_chunk is not None and d.expert_chunk.shape == (8, 4) for d in run.decisions)


def test_the_cli_scores_selects_and_shadows(short_suite, tmp_path, capsys):
    from cosfly_policy.closedloop_cli import main

    suite_path, specs = short_suite
    assert main(["--suite", str(suite_path), "--episodes", "1", "--print-ids"]) == 0
    assert capsys.readouterr().out.strip() == specs[0].episode_id
    out = tmp_path / "shadow.json"
    argv = ["--suite", str(suite_path), "--policy", "pursuit", "--no-render", "--shadow",
            "--json", str(out), "--quiet"]  # fmt: skip
    assert main(argv) == 0
    data = json.loads(out.read_text())
    assert [e["episode_id"] for e in data["episodes"]] == [s.episode_id for s in specs]
    # The expert flew (shadow mode), so every episode follows its own reference path.
    assert all(e["ade"] < 0.5 for e in data["episodes"])
    first = data["summary"]["first_de_m"]
    assert first["windows"] == sum(e["steps"] for e in data["episodes"])
    assert first["hold"] > 0  # the expert moved, so standing still is an error
    assert first["teacher"] == "expert"
    # Against the teacher a residual learns (the prior's chunk, corrected by the map's ray
    # tests), the prior's own first waypoint is closer than to the expert's 28 m move.
    argv[argv.index("--json") + 1] = str(tmp_path / "shadow-correction.json")
    assert main([*argv, "--teacher", "correction"]) == 0
    taught = json.loads((tmp_path / "shadow-correction.json").read_text())["summary"]["first_de_m"]
    assert taught["teacher"] == "correction" and taught["windows"] > 0
    assert taught["policy"] < first["policy"]
    with pytest.raises(SystemExit):
        main(["--suite", str(suite_path), "--policy", "pursuit", "--pursuit", "nope=1"])


def test_pursuit_overrides_reach_a_learned_policys_prior(grey_window):
    from cosfly_policy.closedloop_cli import make
    from cosfly_policy.policies.pursuit import PursuitConfig

    shipped = make("cosfly-vla", None)
    policy = make("cosfly-vla", None, ["standoff_m=20", "open_streets=false"], 0.25)
    assert policy.residual_scale == 0.25
    assert policy.prior.config.standoff_m == 20.0 and not policy.prior.config.open_streets
    # Every other field stays the checkpoint's, not the dataclass default's.
    untouched = {k: v for k, v in vars(shipped.prior.config).items()
                 if k not in ("standoff_m", "open_streets")}  # fmt: skip
    assert {k: vars(policy.prior.config)[k] for k in untouched} == untouched
    assert isinstance(policy.prior.config, PursuitConfig)
    with pytest.raises(SystemExit, match="no pursuit prior"):
        make("servo", None, ["standoff_m=20"])
    with pytest.raises(SystemExit, match="nope"):
        make("cosfly-vla", None, ["nope=1"])
    # The shipped checkpoint serves its own flow step count; --flow-steps overrides it.
    assert shipped.flow_steps == shipped.model.metadata["flow_steps"]
    assert make("cosfly-vla", None, flow_steps=8).flow_steps == 8
    with pytest.raises(SystemExit, match="no flow expert"):
        make("servo", None, flow_steps=4)
    with pytest.raises(SystemExit, match="flow_steps: expected at least 1"):
        make("cosfly-vla", None, flow_steps=0)
    # The shipped checkpoint serves the flow's mean; --flow-source noise samples instead.
    assert shipped.flow_source == "mean"
    assert make("cosfly-vla", None, flow_source="noise").flow_source == "noise"
    with pytest.raises(SystemExit, match="no flow expert"):
        make("pursuit", None, flow_source="noise")
    # --seed picks the flow noise: drawn from noise, two seeds answer the same window with
    # different chunks, and one seed answers it the same way again after a reset.
    window = grey_window()
    chunks = {}
    for seed in (0, 1):
        policy = make("cosfly-vla", None, flow_source="noise", seed=seed)
        assert policy.seed == seed
        chunks[seed] = policy.predict(window).chunk
        policy.reset()
        np.testing.assert_array_equal(policy.predict(window).chunk, chunks[seed])
    assert not np.allclose(chunks[0], chunks[1])
    with pytest.raises(SystemExit, match="no flow expert"):
        make("servo", None, seed=1)
