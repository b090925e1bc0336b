#!/usr/bin/env python3
"""One closed-loop table from several result files, with 95% bootstrap intervals.

Each row is LABEL=FILE[,FILE...]: a scripts/benchmark report.json or a cosfly-closedloop
--json file (both hold report.json episode rows). Episodes are split by their suite.

    python scripts/results_table.py --out docs/results/v3/closed-loop.md \\
        "CosFly-VLA v3 (ROS)=runs/results/v3/ros-seen/report.json,runs/results/v3/ros-unseen/report.json" \\
        "expert=runs/results/v3/expert-seen.json,runs/results/v3/expert-unseen.json"
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cosfly_eval.report import bootstrap_ci, load_results, stats

SPLITS = ("seen-test", "unseen-test")
# (report stats key, column, format); collisions get their interval here, the others from
# report.stats (CI_METRICS).
METRICS = (("sr", "SR", "pct"), ("collision_rate", "Coll.", "pct"), ("tcr", "TCR", "pct"),
           ("atf", "ATF", "num"), ("derr", "dErr (m)", "num"))  # fmt: skip


def cell(results: list, key: str, kind: str) -> str:
    valid = [r for r in results if r.valid]
    if not valid:
        return "-"
    s = stats(valid)
    if kind == "num":
        return f"{s[key]:.1f}"
    ci = s["ci"].get(key)
    if key == "collision_rate":
        ci = bootstrap_ci([float(r.collision) for r in valid])
    return f"{s[key]:.0%} [{ci[0]:.0%}, {ci[1]:.0%}]"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("rows", nargs="+", help="LABEL=FILE[,FILE...]")
    p.add_argument("--out", help="write the markdown here too")
    p.add_argument("--ids-from", default="",
                   help="FILE[,FILE...]: keep only the episodes these result files hold "
                   "(e.g. a 24-episode ablation subset of a row's 48)")  # fmt: skip
    args = p.parse_args(argv)
    keep = {
        r.episode_id
        for f in args.ids_from.split(",")
        if f
        for r in load_results(json.loads(Path(f).read_text()))
    }
    header = ["Method", "n"]
    for split in SPLITS:
        header += [f"{name} {split.split('-')[0]}" for _, name, _ in METRICS]
    header += ["SR seen Hard", "SR unseen Hard"]
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    for spec in args.rows:
        label, _, files = spec.partition("=")
        results = [
            r
            for f in files.split(",")
            for r in load_results(json.loads(Path(f).read_text()))
            if not keep or r.episode_id in keep
        ]
        by = {s: [r for r in results if r.suite == s] for s in SPLITS}
        cells = [label, "/".join(str(sum(r.valid for r in by[s])) for s in SPLITS)]
        for split in SPLITS:
            cells += [cell(by[split], k, kind) for k, _, kind in METRICS]
        for split in SPLITS:
            hard = [r for r in by[split] if r.difficulty == "Hard"]
            cells.append(cell(hard, "sr", "pct").split(" ")[0])
        lines.append("| " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
