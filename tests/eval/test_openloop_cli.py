"""cosfly-openloop: entries, and one short expert rollout scored for two policies."""

from __future__ import annotations

import json

import pytest
from cosfly_eval.openloop_cli import Entry, main


def test_entries_parse_and_bad_ones_name_the_problem():
    e = Entry.parse("with CoT=cosfly-vla,checkpoint=runs/cot,think=1")
    assert (e.label, e.policy, e.options) == ("with CoT", "cosfly-vla",
                                              {"checkpoint": "runs/cot", "think": True})  # fmt: skip
    for bad, needle in (("servo", "LABEL=POLICY"), ("x=expert", "unknown policy"),
                        ("x=servo,checkpoint=a", "bad option"),
                        ("x=openvla-style,think=1", "bad option")):  # fmt: skip
        with pytest.raises(ValueError, match=needle):
            Entry.parse(bad)


def test_two_policies_answer_the_same_windows(tmp_path):
    from cosfly_sim.env import TrackingEnv
    from cosfly_sim.generation import sample_spec
    from cosfly_sim.suites import SUITE_VERSION, Suite

    env = TrackingEnv(render=False)
    try:
        spec = sample_spec(env, "ol-test", "downtown", 0, 5, planned_frames=55)
    finally:
        env.close()
    suite = tmp_path / "ol-test.json"
    Suite("ol-test", SUITE_VERSION, [spec]).save(suite)
    out = tmp_path / "out"
    argv = ["--out", str(out), "--threads", "1", "--suite", f"{suite}={spec.episode_id}",
            "servo=servo", "untrained=cosfly-vla,checkpoint=random"]  # fmt: skip
    assert main(argv) == 0
    doc = json.loads((out / "openloop.json").read_text())
    (counts,) = doc["windows"].values()
    assert sum(counts.values()) >= 2
    labels = [r["policy"] for r in doc["results"]]
    assert labels == ["servo", "untrained"]
    for r in doc["results"]:
        assert r["all"]["windows"] == sum(counts.values()) and r["all"]["ade"] >= 0
    table = (out / "openloop.md").read_text()
    assert "| servo |" in table and "| untrained |" in table

    assert main(["--out", str(out), "--suite", f"{suite}=nope", "servo=servo"]) == 2
