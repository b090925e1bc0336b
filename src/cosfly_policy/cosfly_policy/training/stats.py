"""Data statistics in the layout of the paper's tables (training-data statistics, CPT
composition), written as ``<root>/stats.json`` and ``<root>/stats.md``.

Sample counts skipped at training time (corrupt images, malformed lines) are added by the
trainer to its own log; here are the counts of what the data stage produced and dropped.
"""

from __future__ import annotations

import json
from pathlib import Path

from cosfly_policy.training.buckets import BUCKETS
from cosfly_policy.training.spatial_qa import ROLES, TASKS


def _n(counts: dict, key: str) -> int:
    return int(counts.get(key, 0))


def stats_markdown(counts: dict) -> str:
    c = lambda k: f"{_n(counts, k):,}"  # noqa: E731
    lines = [
        "# CosFly training data statistics",
        "",
        "## Training data statistics (paper table `tab:training_data_stats`)",
        "",
        "| Phase | Scale | Data / split role |",
        "| --- | --- | --- |",
        f"| CPT | {c('cpt_samples')} samples | sim-derived spatial questions over the train-split "
        "frames (no external datasets) |",
        f"| Three-stage SFT | {c('clean_trajectories')} clean trajectories / "
        f"{c('sft_samples')} samples | train split; {c('default')} natural windows "
        "(max_invisible=2) + the miner's windows for stage 3 |",
        f"| Long-occ mining | {c('candidates')} candidates | relaxed miner admits "
        f"{c('mined_4of5')} windows with 4-of-5 invisible inputs and {c('mined_5of5')} with "
        "5-of-5 invisible inputs |",
        f"| CoT training | {c('cot_samples')} samples | privileged-teacher traces for hard / "
        "long-occlusion windows; lambda_lm = 0.1 |",
        "",
        "## Trajectory filter",
        "",
        "| Raw trajectories | Collisions dropped | n_bad >= 5 dropped | Unreadable | Clean |",
        "| --- | --- | --- | --- | --- |",
        f"| {c('raw_trajectories')} | {c('dropped_collision')} | {c('dropped_n_bad')} | "
        f"{c('unreadable_trajectories')} | {c('clean_trajectories')} |",
        "",
        f"Frames: {c('raw_frames')} raw, {c('clean_frames')} in clean trajectories. "
        f"Map families: {json.dumps(counts.get('map_families', {}))}.",
        "",
        "## Stage-3 buckets (priority rule)",
        "",
        "| Bucket | Windows |",
        "| --- | --- |",
        *[f"| {b} | {c('bucket:' + b)} |" for b in BUCKETS],
        "",
        "## CPT-stage data composition (paper table `tab:cpt_data`)",
        "",
        "| Source | Samples | Role in CPT |",
        "| --- | --- | --- |",
        *[f"| sim: {t} | {c('cpt:' + t)} | {ROLES[t]} |" for t in TASKS],
        f"| **Total** | {c('cpt_samples')} | balanced by rotating the task over frames |",
    ]
    problems = counts.get("problems") or []
    if problems:
        lines += ["", "## Problems", "", *[f"- {p}" for p in problems]]
    return "\n".join(lines) + "\n"


def write_stats(root: Path, counts: dict, extra: dict | None = None) -> Path:
    root = Path(root)
    doc = dict(counts, **(extra or {}))
    (root / "stats.json").write_text(json.dumps(doc, indent=2, sort_keys=True))
    (root / "stats.md").write_text(stats_markdown(doc))
    return root / "stats.md"
