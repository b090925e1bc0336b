#!/usr/bin/env python3
"""SR, collisions and occlusion rate per map family, one row per result file.

Each row is LABEL=FILE: a cosfly-closedloop --json file, a scripts/benchmark report.json
(episode rows) or a bench/side_oracle.py --json file (episode rows). Episode ids are
looked up in the shipped suites for their family.

    python scripts/family_table.py --out docs/results/unseen-val/families.md \\
        "prior=runs/results/unseen-val/pursuit-unseen-val.json" \\
        "expert=runs/results/unseen-val/expert-unseen-val.json"
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path


def family_counts(path: Path, family_of: dict[str, str]) -> dict[str, dict]:
    """{family: {"episodes", "sr", "collisions", "occ_rate"}} from one result file."""
    doc = json.loads(path.read_text())
    rows = doc.get("episodes") or doc.get("rows") or []
    out: dict[str, dict] = defaultdict(
        lambda: {"episodes": 0, "sr": 0, "collisions": 0, "occ_rate": 0.0}
    )
    for row in rows:
        family = family_of.get(row["episode_id"])
        if family is None:
            raise SystemExit(f"{path}: episode {row['episode_id']!r} is in no shipped suite")
        c = out[family]
        c["episodes"] += 1
        c["sr"] += int(bool(row["sr"]))
        c["collisions"] += int(bool(row["collision"]))
        c["occ_rate"] += float(row["occ_rate"])
    for c in out.values():
        c["occ_rate"] /= c["episodes"]
    return dict(out)


def table(rows: list[tuple[str, dict[str, dict]]]) -> str:
    families = sorted({f for _, counts in rows for f in counts})
    head = ["Method", "SR all", *[f"SR {f}" for f in families], "Coll. all", "occ_rate all"]
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for label, counts in rows:
        n = sum(c["episodes"] for c in counts.values())
        sr = sum(c["sr"] for c in counts.values())
        coll = sum(c["collisions"] for c in counts.values())
        occ = sum(c["occ_rate"] * c["episodes"] for c in counts.values()) / max(n, 1)
        per = [
            f"{counts[f]['sr']}/{counts[f]['episodes']}" if f in counts else "-" for f in families
        ]
        cells = [label, f"{sr / max(n, 1):.0%} ({sr}/{n})", *per, f"{coll / max(n, 1):.0%}"]
        lines.append("| " + " | ".join([*cells, f"{occ:.2f}"]) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("rows", nargs="+", help="LABEL=FILE")
    p.add_argument("--out", help="write the markdown here too")
    args = p.parse_args(argv)
    from cosfly_sim.suites import SHIPPED, load_suite

    family_of = {e.episode_id: e.map_family for n in SHIPPED for e in load_suite(n).episodes}
    rows = []
    for item in args.rows:
        label, sep, path = item.partition("=")
        if not sep or not Path(path).is_file():
            print(
                f"family_table: {item!r}: expected LABEL=FILE (an existing file)", file=sys.stderr
            )
            return 2
        rows.append((label, family_counts(Path(path), family_of)))
    text = table(rows)
    print(text, end="")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
