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

import numpy as np
from cosfly_eval.report import bootstrap_ci

SPLITS = ("seen-test", "unseen-test")
METRICS = (("sr", "SR", "{:.0%}"), ("collision", "Coll.", "{:.0%}"), ("tcr", "TCR", "{:.0%}"),
           ("atf", "ATF", "{:.1f}"), ("derr", "dErr (m)", "{:.1f}"))  # fmt: skip


def load(files: list[str]) -> list[dict]:
    rows = []
    for f in files:
        data = json.loads(Path(f).read_text())
        rows += [e for e in data["episodes"] if e.get("valid", True)]
    return rows


def cell(rows: list[dict], key: str, fmt: str) -> str:
    if not rows:
        return "-"
    vals = [float(r[key]) for r in rows]
    lo, hi = bootstrap_ci(vals)
    if key in ("sr", "collision", "tcr"):
        return f"{fmt.format(np.mean(vals))} [{lo:.0%}, {hi:.0%}]"
    return fmt.format(np.mean(vals))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("rows", nargs="+", help="LABEL=FILE[,FILE...]")
    p.add_argument("--out", help="write the markdown here too")
    args = p.parse_args(argv)
    header = ["Method", "n"]
    for split in SPLITS:
        header += [f"{name} {split.split('-')[0]}" for _, name, _ in METRICS]
    header += ["SR seen Hard", "SR unseen Hard"]
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    for spec in args.rows:
        label, _, files = spec.partition("=")
        rows = load(files.split(","))
        by = {s: [r for r in rows if r["suite"] == s] for s in SPLITS}
        cells = [label, "/".join(str(len(by[s])) for s in SPLITS)]
        for split in SPLITS:
            cells += [cell(by[split], k, f) for k, _, f in METRICS]
        for split in SPLITS:
            hard = [r for r in by[split] if r["difficulty"] == "Hard"]
            cells.append(cell(hard, "sr", "{:.0%}").split(" ")[0])
        lines.append("| " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
