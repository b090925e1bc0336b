"""cosfly-compare: entry parsing and pooling per-suite reports under the entries' labels."""

from __future__ import annotations

import json

import pytest
from cosfly_eval.compare import Entry, main, pooled_report
from cosfly_eval.evaluator import EpisodeResult
from cosfly_eval.report import build_report, write_json


def _result(episode_id: str, suite: str, sr: bool, policy: str) -> EpisodeResult:
    return EpisodeResult(
        episode_id=episode_id, suite=suite, difficulty="Hard", valid=True, reason="", sr=sr,
        tcr=0.5 if sr else 0.1, atf=35 if sr else 4, ade=1.0, derr=2.0, occ_rate=0.2,
        occ_streak_s=1.0, collision=not sr, frames=180, steps=35, policy=policy,
    )  # fmt: skip


def test_entries_parse_and_bad_ones_name_the_problem():
    e = Entry.parse("vla (pred)=cosfly-vla,history=predicted,checkpoint=ck/a,seed=3")
    assert (e.label, e.policy, e.history, e.checkpoint, e.seed) == (
        "vla (pred)", "cosfly-vla", "predicted", "ck/a", 3,
    )  # fmt: skip
    assert e.folder() == "vla__pred_"
    assert Entry.parse("servo=servo").history == "truth"
    for bad, needle in (("servo", "LABEL=POLICY"), ("x=pid", "unknown policy 'pid'"),
                        ("x=servo,history=maybe", "bad option history='maybe'")):  # fmt: skip
        with pytest.raises(ValueError, match=needle):
            Entry.parse(bad)


def test_reports_pool_under_the_entry_labels(tmp_path, capsys):
    entries = [Entry("A (truth)", "cosfly-vla"), Entry("B", "servo")]
    flown = {("A (truth)", "seen-test"): [True, True], ("A (truth)", "unseen-test"): [False],
             ("B", "seen-test"): [False, False], ("B", "unseen-test"): [True]}  # fmt: skip
    for entry in entries:
        for suite in ("seen-test", "unseen-test"):
            results = [_result(f"{suite}-{i}", suite, sr, entry.policy)
                       for i, sr in enumerate(flown[(entry.label, suite)])]  # fmt: skip
            write_json(build_report(results), tmp_path / entry.folder() / suite / "report.json")
    suites = {"seen-test": "x", "unseen-test": "y"}
    report = pooled_report(tmp_path, entries, suites)
    policies = report["aggregate"]["policies"]
    assert set(policies) == {"A (truth)", "B"}
    assert policies["A (truth)"]["splits"]["seen-test"]["all"]["sr"] == 1.0
    assert policies["A (truth)"]["splits"]["unseen-test"]["all"]["sr"] == 0.0
    assert policies["B"]["splits"]["unseen-test"]["all"]["sr"] == 1.0
    assert not report["errors"]

    # --report-only pools what is there and names what is missing.
    (tmp_path / "B" / "unseen-test" / "report.json").unlink()
    argv = ["--out", str(tmp_path), "--report-only", "--suite", "seen-test=x",
            "--suite", "unseen-test=y", "A (truth)=cosfly-vla", "B=servo"]  # fmt: skip
    assert main(argv) == 0
    pooled = json.loads((tmp_path / "report.json").read_text())
    assert any("B / unseen-test: no report" in e for e in pooled["errors"])
    table = (tmp_path / "report.md").read_text()
    assert "| A (truth) |" in table and "| B |" in table


def test_bad_arguments_exit_2_with_a_message(tmp_path, capsys):
    assert main(["--out", str(tmp_path), "--suite", "seen-test", "a=servo"]) == 2
    assert "expected SUITE=ID" in capsys.readouterr().err
    assert main(["--out", str(tmp_path), "--suite", "s=x", "a=servo", "a=expert"]) == 2
    assert "unique" in capsys.readouterr().err
