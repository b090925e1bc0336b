"""Aggregation, bootstrap confidence intervals and the tables."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from cosfly_eval.evaluator import EpisodeResult
from cosfly_eval.report import aggregate, bootstrap_ci, build_report, markdown_tables


def result(
    eid,
    suite="seen-test",
    grade="Easy",
    sr=True,
    atf=35,
    ade=5.0,
    valid=True,
    policy="cosfly-vla",
    run="",
):
    return EpisodeResult(
        episode_id=eid, suite=suite, difficulty=grade, valid=valid, reason="" if valid else "never ended",
        sr=sr if valid else None, tcr=0.9 if valid else None, atf=atf if valid else None,
        ade=ade if valid else None, derr=2.0 if valid else None, occ_rate=0.1 if valid else None,
        occ_streak_s=1.5 if valid else None, collision=False, frames=180, steps=35, policy=policy, run=run,
    )  # fmt: skip


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_bootstrap_ci_contains_the_mean_and_is_deterministic(seed):
    rng = np.random.default_rng(100 + seed)
    for values in (
        rng.normal(8.0, 3.0, 40),
        rng.integers(0, 2, 25).astype(float),
        rng.exponential(2.0, 12),
    ):
        lo, hi = bootstrap_ci(values, resamples=500, seed=seed)
        assert lo <= values.mean() <= hi
        assert lo < hi
        assert bootstrap_ci(values, resamples=500, seed=seed) == (lo, hi)
    wide = bootstrap_ci(rng.normal(0, 10, 10), seed=seed)
    narrow = bootstrap_ci(rng.normal(0, 1, 1000), seed=seed)
    assert wide[1] - wide[0] > narrow[1] - narrow[0]


def test_bootstrap_ci_edge_cases():
    assert all(math.isnan(x) for x in bootstrap_ci([]))
    assert bootstrap_ci([0.7, 0.7, 0.7]) == (0.7, 0.7)
    a = bootstrap_ci([0, 1, 1, 0, 1, 1, 1], seed=0)
    b = bootstrap_ci([0, 1, 1, 0, 1, 1, 1], seed=1)
    assert a != b  # the seed matters


def test_aggregate_per_split_and_grade_excludes_invalid():
    rs = [
        result("s1", sr=True, atf=35, ade=4.0),
        result("s2", grade="Hard", sr=False, atf=10, ade=10.0),
        result("s3", valid=False),
        result("u1", suite="unseen-test", grade="Medium", sr=True, atf=30, ade=6.0),
    ]
    agg = aggregate(rs, resamples=200)
    assert agg["all"]["episodes"] == 4 and agg["all"]["valid"] == 3
    assert agg["all"]["sr"] == pytest.approx(2 / 3)
    assert agg["all"]["atf"] == pytest.approx(75 / 3)
    seen = agg["splits"]["seen-test"]
    assert seen["all"]["valid"] == 2 and seen["all"]["ade"] == pytest.approx(7.0)
    assert seen["Easy"]["episodes"] == 2 and seen["Easy"]["valid"] == 1
    assert seen["Hard"]["sr"] == 0.0
    assert seen["Medium"]["episodes"] == 0 and seen["Medium"]["sr"] is None
    assert agg["splits"]["unseen-test"]["Medium"]["atf"] == 30.0
    assert list(agg["splits"]) == ["seen-test", "unseen-test"]


def test_report_is_strict_json_and_the_table_has_one_row_per_policy():
    rs = [
        result("s1"),
        result("s2", policy="servo", sr=False),
        result("u1", suite="unseen-test", policy="servo"),
    ]
    rs[0].ade = float("nan")  # must come out as null, not NaN
    report = build_report(rs, resamples=100)
    text = json.dumps(report, allow_nan=False)
    assert json.loads(text)["episodes"][0]["ade"] is None
    table = markdown_tables(report)
    header = table.splitlines()[2]
    assert header.startswith(
        "| Method | SR↑ Seen | SR↑ Unseen | TCR↑ Seen | TCR↑ Unseen | ATF↑ Seen"
    )
    rows = [
        line
        for line in table.splitlines()
        if line.startswith("| cosfly-vla |") or line.startswith("| servo |")
    ]
    assert rows[0].startswith("| cosfly-vla | 100% | -- |")
    assert rows[1].startswith("| servo | 0% | 100% |")


def test_several_runs_aggregate_across_runs():
    rs = [result("s1", run="seed0", sr=True), result("s2", run="seed0", sr=True)]
    rs += [result("s1", run="seed1", sr=False), result("s2", run="seed1", sr=True)]
    agg = aggregate(rs, resamples=100)
    assert agg["runs"]["seed0"]["sr"] == 1.0 and agg["runs"]["seed1"]["sr"] == 0.5
    assert agg["across_runs"]["sr"]["mean"] == pytest.approx(0.75)
    assert agg["across_runs"]["sr"]["std"] == pytest.approx(np.std([1.0, 0.5], ddof=1))
