"""``cosfly-compare``: one closed-loop table over several tracker configurations.

Each ENTRY is ``LABEL=POLICY[,history=truth|predicted][,checkpoint=PATH][,seed=N]``. For
every entry and suite it runs the benchmark runner (``scripts/benchmark``: the real bridge,
tracker and recorder nodes, rosbag2 bags) into ``OUT/LABEL/SUITE/`` (resumable: scored
episodes are skipped), then pools the per-suite reports under the entries' labels into
``OUT/report.json`` and ``OUT/report.md`` (the paper's layout, bootstrap CIs per grade;
``--name`` changes the file names, so several tables can share the recorded episodes).

The same episode ids go to every entry, so the rows compare like with like.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

from cosfly_eval import benchmark
from cosfly_eval.entries import parse_suites, split_entry
from cosfly_eval.report import build_report, load_results, markdown_tables, write_json

EPILOG = """\
example (the model card's table):
  cosfly-compare --out runs/compare \\
      --suite seen-test=seen-test-0000,seen-test-0034 --suite unseen-test=unseen-test-0000 \\
      "cosfly-vla (truth)=cosfly-vla" "cosfly-vla (predicted)=cosfly-vla,history=predicted" \\
      servo=servo expert=expert
"""


@dataclass
class Entry:
    label: str
    policy: str
    history: str = "truth"
    checkpoint: str = ""
    seed: int = 0

    @staticmethod
    def parse(text: str) -> Entry:
        label, policy, options = split_entry(text, benchmark.POLICIES)
        entry = Entry(label, policy)
        for key, value in options:
            if key == "history" and value in ("truth", "predicted"):
                entry.history = value
            elif key == "checkpoint" and value:
                entry.checkpoint = value
            elif key == "seed" and value.lstrip("-").isdigit():
                entry.seed = int(value)
            else:
                raise ValueError(f"entry {text!r}: bad option {key}={value!r} (history=truth|"
                                 "predicted, checkpoint=PATH, seed=N)")  # fmt: skip
        return entry

    def folder(self) -> str:
        return "".join(c if c.isalnum() or c in "-_." else "_" for c in self.label)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cosfly-compare",
        description="Fly several tracker configurations over the same episodes and pool "
        "them into one closed-loop table (report.json, report.md with bootstrap CIs).",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("entries", nargs="+", metavar="ENTRY",
                   help="LABEL=POLICY[,history=truth|predicted][,checkpoint=PATH][,seed=N]")  # fmt: skip
    p.add_argument("--suite", action="append", required=True, metavar="SUITE=IDS",
                   help="a suite and its comma-separated episode ids (repeatable)")  # fmt: skip
    p.add_argument("--out", type=Path, required=True, help="output folder (resumable)")
    p.add_argument("--image-format", default="jpeg", choices=("raw", "jpeg"),
                   help="camera in the bags (default jpeg: ~10x smaller)")  # fmt: skip
    p.add_argument("--no-plots", action="store_true", help="skip the per-episode plots")
    p.add_argument("--workers", type=int, default=1,
                   help="node graphs per benchmark run (scripts/benchmark --workers)")  # fmt: skip
    p.add_argument("--ray", default="off", help="scripts/benchmark --ray (off|local|ADDRESS)")
    p.add_argument("--name", default="report",
                   help="write OUT/NAME.json and OUT/NAME.md (default report), so several "
                   "tables can share one OUT and its recorded episodes")  # fmt: skip
    p.add_argument("--report-only", action="store_true",
                   help="fly nothing; pool the reports already in OUT")  # fmt: skip
    return p


def pooled_report(out: Path, entries: list[Entry], suites: dict[str, list[str]]) -> dict:
    """Every entry's per-suite results relabelled with the entry's label, in entry order."""
    results, errors = [], []
    for entry in entries:
        for suite in suites:
            path = out / entry.folder() / suite / "report.json"
            if not path.is_file():
                errors.append(f"{entry.label} / {suite}: no report at {path}")
                continue
            report = json.loads(path.read_text())
            for result in load_results(report):
                result.policy = entry.label
                results.append(result)
            errors += report.get("errors", [])
    return build_report(results, errors)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        entries = [Entry.parse(e) for e in args.entries]
        suites = parse_suites(args.suite)
    except ValueError as exc:
        print(f"cosfly-compare: error: {exc}", file=sys.stderr)
        return 2
    if len({e.label for e in entries}) != len(entries):
        print("cosfly-compare: error: entry labels must be unique", file=sys.stderr)
        return 2
    failed = []
    for entry in entries if not args.report_only else []:
        for suite, ids in suites.items():
            print(f"[compare] {entry.label}: {suite}", flush=True)
            argv = ["--suite", suite, "--episode-ids", ",".join(ids), "--policy", entry.policy,
                    "--history-source", entry.history, "--seeds", str(entry.seed),
                    "--image-format", args.image_format, "--workers", str(args.workers),
                    "--ray", args.ray,
                    "--out", str(args.out / entry.folder() / suite)]  # fmt: skip
            if entry.checkpoint:
                argv += ["--checkpoint", entry.checkpoint]
            if args.no_plots:
                argv.append("--no-plots")
            if benchmark.main(argv) != 0:
                failed.append(f"{entry.label} / {suite}")
    report = pooled_report(args.out, entries, suites)
    write_json(report, args.out / f"{args.name}.json")
    table = markdown_tables(report)
    (args.out / f"{args.name}.md").write_text(table)
    print(table)
    for line in failed:
        print(f"cosfly-compare: {line}: the benchmark run reported a failure", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
