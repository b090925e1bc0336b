"""``cosfly-eval``: closed-loop metrics from bags (DESIGN.md sections 2, 6 and 9).

Exit status: 0 when every input was read; 1 when an input could not be read (the message
names the file; the report is still written for everything else) or no episode was found;
2 for usage errors.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

EPILOG = """\
examples:
  cosfly-eval runs/bench/bags --json runs/bench/report.json --markdown runs/bench/table.md
  cosfly-eval runs/a/bags/seen-test-0003 --json r.json --plots runs/a/plots
  cosfly-eval --merge seed0/report.json seed1/report.json --json all.json --markdown all.md

BAG may be one rosbag2 folder, a recorder output folder holding many segment folders
(an episode may span several), or anything above them; mcap and sqlite3 bags both work.
Unclosed segments are reported (restore them with `cosfly-bag recover SEGMENT`).
Episodes that cannot be scored (never ended, topics missing, frames lost) are listed as
invalid with the reason; all the others are still scored.
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cosfly-eval",
        description="Closed-loop tracking metrics (SR, TCR, ATF, ADE, dErr, occ_rate, "
        "occ_streak_s) per episode from rosbag2 bags, aggregated per split and grade.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "inputs",
        nargs="+",
        metavar="BAG",
        help="bag folders or folders of segments (report.json files with --merge)",
    )
    p.add_argument("--json", type=Path, metavar="FILE", help="write report.json here")
    p.add_argument("--csv", type=Path, metavar="FILE", help="write one CSV row per episode here")
    p.add_argument("--markdown", type=Path, metavar="FILE", help="write the Markdown tables here")
    p.add_argument(
        "--plots",
        type=Path,
        metavar="DIR",
        help="write a top-down trajectory and a visibility timeline per episode here",
    )
    p.add_argument(
        "--merge",
        action="store_true",
        help="inputs are report.json files of several runs/seeds: pool them",
    )
    p.add_argument(
        "--run", default="", metavar="LABEL", help="label the episodes with this run/seed name"
    )
    p.add_argument(
        "--with-images",
        action="store_true",
        help="also read the camera payloads (slower; only checks they deserialise)",
    )
    p.add_argument(
        "--bootstrap",
        type=int,
        default=1000,
        metavar="N",
        help="bootstrap resamples for the confidence intervals (default 1000)",
    )
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed (default 0)")
    p.add_argument(
        "-q", "--quiet", action="store_true", help="no per-episode lines or table on stdout"
    )
    return p


def _safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text) or "episode"


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # Imported after parsing so --help is instant.
    from cosfly_eval import report as rep
    from cosfly_eval.evaluator import evaluate_bags, metrics_line

    errors: list[str] = []
    episodes = []
    if args.merge:
        missing = [p for p in args.inputs if not Path(p).is_file()]
        if missing:
            print(f"cosfly-eval: error: {missing[0]}: no such report file", file=sys.stderr)
            return 1
        try:
            report = rep.merge_reports(args.inputs, args.bootstrap, args.seed)
        except (ValueError, KeyError, TypeError) as err:
            print(f"cosfly-eval: error: cannot merge reports: {err}", file=sys.stderr)
            return 1
        results = rep.load_results(report)
    else:
        ev = evaluate_bags(
            args.inputs, skip_images=not args.with_images, run=args.run, progress=not args.quiet
        )
        results, errors, episodes = ev.results, ev.errors, ev.episodes
        report = rep.build_report(results, errors, args.bootstrap, args.seed)

    if not args.quiet:
        for r in results:
            print(metrics_line(r))
        if results:
            print()
            print(rep.markdown_tables(report))
    if args.json:
        rep.write_json(report, args.json)
    if args.csv:
        rep.write_csv(results, args.csv)
    if args.markdown:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(rep.markdown_tables(report))
    if args.plots and episodes:
        from cosfly_eval import plots

        args.plots.mkdir(parents=True, exist_ok=True)
        for ep, r in zip(episodes, results, strict=True):
            if ep.series is None:
                continue
            stem = _safe_name(
                f"{ep.episode_id}-{ep.occurrence}" if ep.occurrence else ep.episode_id
            )
            plots.trajectory_plot(ep, r, args.plots / f"{stem}_topdown.png")
            plots.visibility_timeline(ep, r, args.plots / f"{stem}_timeline.png")

    for line in errors:
        print(f"cosfly-eval: error: {line}", file=sys.stderr)
    if not results:
        if not errors:
            print(
                "cosfly-eval: error: no episodes found in " + ", ".join(args.inputs),
                file=sys.stderr,
            )
        return 1
    invalid = sum(not r.valid for r in results)
    if invalid and not args.quiet:
        print(
            f"cosfly-eval: {invalid} of {len(results)} episode(s) invalid (see reason)",
            file=sys.stderr,
        )
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
