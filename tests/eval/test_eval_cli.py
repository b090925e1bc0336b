"""``cosfly-eval`` as a subprocess: bad inputs give a clean, named error and a non-zero exit
while the good bags are still scored; outputs in the DESIGN.md schema."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
from cosfly_eval.synth_bag import COLLISION, SynthEpisode, episode_messages, write_bag


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "cosfly_eval.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
    )


def good_bags(root: Path) -> None:
    vis = np.ones(20, bool)
    write_bag(
        root / "good" / "a",
        episode_messages(SynthEpisode("seen-test-0001", vis, planned_frames=20, policy="servo")),
    )
    coll = SynthEpisode(
        "unseen-test-0002",
        np.ones(8, bool),
        planned_frames=20,
        steps=1,
        state=COLLISION,
        suite="unseen-test",
        difficulty="Hard",
    )
    write_bag(root / "good" / "b", episode_messages(coll, log_offset_s=30.0), storage="sqlite3")


def test_bad_inputs_are_named_and_the_rest_is_scored(tmp_path):
    good_bags(tmp_path)
    # A closed bag cut in half, a bag whose mcap is garbage, an unclosed segment, an empty folder.
    write_bag(
        tmp_path / "trunc",
        episode_messages(SynthEpisode("seen-test-0009", np.ones(20, bool), planned_frames=20)),
    )
    mcap = next((tmp_path / "trunc").glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 2])
    shutil.copytree(tmp_path / "good" / "a", tmp_path / "garbage")
    next((tmp_path / "garbage").glob("*.mcap")).write_bytes(
        b"\x89MCAP0\r\n" + bytes(range(256)) * 8
    )
    (tmp_path / "rec" / "seg-0007").mkdir(parents=True)
    (tmp_path / "rec" / "seg-0007" / "seg-0007.mcap").write_bytes(data[:900])
    (tmp_path / "empty").mkdir()

    out = tmp_path / "out"
    proc = run_cli(
        str(tmp_path / "good"), str(tmp_path / "trunc"), str(tmp_path / "garbage"), str(tmp_path / "rec"),
        str(tmp_path / "empty"), "--json", str(out / "report.json"), "--csv", str(out / "r.csv"),
        "--markdown", str(out / "t.md"), "-q",
    )  # fmt: skip
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    for name in ("trunc", "garbage", "seg-0007", "empty"):
        assert str(tmp_path / name) in proc.stderr or name in proc.stderr, (name, proc.stderr)
    assert "cosfly-bag recover" in proc.stderr

    report = json.loads((out / "report.json").read_text())
    assert set(report) >= {"episodes", "aggregate"}
    eps = {e["episode_id"]: e for e in report["episodes"]}
    assert set(eps) == {"seen-test-0001", "unseen-test-0002"}
    a, b = eps["seen-test-0001"], eps["unseen-test-0002"]
    assert list(a)[:15] == [
        "episode_id", "suite", "difficulty", "valid", "reason", "sr", "tcr", "atf", "ade",
        "derr", "occ_rate", "occ_streak_s", "collision", "frames", "steps",
    ]  # fmt: skip
    assert a["sr"] is True and a["collision"] is False and a["atf"] == 3 and a["frames"] == 20
    assert (
        isinstance(a["tcr"], float) and isinstance(a["ade"], float) and isinstance(a["steps"], int)
    )
    # Collision during step 1 (frames 0..7): ATF 0, TCR 8/20.
    assert b["sr"] is False and b["collision"] is True and b["atf"] == 0
    assert abs(b["tcr"] - 0.4) < 1e-9
    agg = report["aggregate"]
    assert agg["splits"]["seen-test"]["all"]["sr"] == 1.0
    assert agg["splits"]["unseen-test"]["Hard"]["valid"] == 1
    assert agg["all"]["valid"] == 2 and agg["all"]["collision_rate"] == 0.5
    assert len(report["errors"]) == 4

    rows = list(csv.DictReader((out / "r.csv").open()))
    assert [r["episode_id"] for r in rows] == ["seen-test-0001", "unseen-test-0002"]
    table = (out / "t.md").read_text()
    assert "| Method | SR↑ Seen | SR↑ Unseen | TCR↑ Seen |" in table
    assert "| servo | 100% | -- |" in table


def test_only_bad_input_fails_cleanly(tmp_path):
    proc = run_cli(str(tmp_path / "missing"), "--json", str(tmp_path / "r.json"))
    assert proc.returncode == 1
    assert "missing: no such file or folder" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_merge_reports_of_two_seeds(tmp_path):
    good_bags(tmp_path)
    for seed in ("seed0", "seed1"):
        assert (
            run_cli(
                str(tmp_path / "good"), "--json", str(tmp_path / f"{seed}.json"), "-q"
            ).returncode
            == 0
        )
    proc = run_cli(
        "--merge",
        str(tmp_path / "seed0.json"),
        str(tmp_path / "seed1.json"),
        "--json",
        str(tmp_path / "all.json"),
        "--markdown",
        str(tmp_path / "all.md"),
        "-q",
    )
    assert proc.returncode == 0, proc.stderr
    merged = json.loads((tmp_path / "all.json").read_text())
    assert len(merged["episodes"]) == 4
    assert {e["run"] for e in merged["episodes"]} == {"seed0", "seed1"}
    assert merged["aggregate"]["across_runs"]["runs"] == 2
    assert merged["aggregate"]["across_runs"]["sr"] == {"mean": 0.5, "std": 0.0}
    assert "Across 2 runs" in (tmp_path / "all.md").read_text()


def test_help_names_the_outputs():
    proc = run_cli("--help")
    assert proc.returncode == 0
    for flag in ("--json", "--csv", "--markdown", "--plots", "--merge"):
        assert flag in proc.stdout
