"""``cosfly-bag``: inspect CosFly bags and recover segments of a killed recorder.

cosfly-bag recover SEGMENT_OR_FOLDER...   rebuild unclosed segments (in place; the
                                          original is kept as <segment>.unclosed)
cosfly-bag info BAG_OR_FOLDER... [--json] storage, duration and topic counts
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from tqdm import tqdm

from cosfly_eval.bag_io import BagError, bag_info, find_bags, find_unclosed
from cosfly_eval.recovery import recover


def _recover(args: argparse.Namespace) -> int:
    segments: list[Path] = []
    for path in map(Path, args.paths):
        if not path.exists():
            print(f"cosfly-bag: {path}: no such file or folder", file=sys.stderr)
            return 2
        found = find_unclosed(path)
        if not found and args.out is None:
            print(f"{path}: nothing to recover (no unclosed segment)")
        segments += found
    if args.out is not None and len(segments) != 1:
        print("cosfly-bag: --out takes exactly one unclosed segment", file=sys.stderr)
        return 2
    status = 0
    reports = []
    for seg in tqdm(
        segments, desc="recovering", unit="segment", disable=len(segments) < 2 or args.json
    ):
        try:
            report = recover(seg, out=args.out)
        except BagError as err:
            print(f"cosfly-bag: {err}", file=sys.stderr)
            status = 1
            continue
        reports.append(report.__dict__)
        if not args.json:
            topics = ", ".join(f"{t} {n}" for t, n in sorted(report.topics.items()))
            print(
                f"{report.segment}: recovered {report.messages} messages in {report.seconds:.2f} s"
                f" -> {report.output} ({report.storage}; {topics or 'no messages'})"
            )
    if args.json:
        print(json.dumps(reports, indent=2))
    return status


def _info(args: argparse.Namespace) -> int:
    infos = []
    status = 0
    for path in args.paths:
        try:
            bags = find_bags(path)
            if not bags:
                raise BagError(f"{path}: no closed rosbag2 folder found")
            infos += [bag_info(b) for b in bags]
        except BagError as err:
            print(f"cosfly-bag: {err}", file=sys.stderr)
            status = 1
        for seg in find_unclosed(path) if Path(path).exists() else []:
            print(f"{seg}: unclosed segment (run: cosfly-bag recover {seg})", file=sys.stderr)
    if args.json:
        print(json.dumps(infos, indent=2))
    else:
        for info in infos:
            print(
                f"{info['path']}: {info['storage']}, {info['message_count']} messages, {info['duration_s']:.1f} s"
            )
            for topic, t in sorted(info["topics"].items()):
                print(f"  {topic:40s} {t['count']:8d}  {t['type']}")
    return status


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="cosfly-bag", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("recover", help="rebuild unclosed segments into closed rosbag2 folders")
    rec.add_argument("paths", nargs="+", help="an unclosed segment folder, or a folder to search")
    rec.add_argument(
        "--out",
        type=Path,
        help="write the closed bag here instead (one segment; original untouched)",
    )
    rec.add_argument("--json", action="store_true", help="print the recovery reports as JSON")
    rec.set_defaults(func=_recover)
    info = sub.add_parser("info", help="storage, duration and per-topic counts of bags")
    info.add_argument("paths", nargs="+", help="a bag folder, or a folder to search")
    info.add_argument("--json", action="store_true", help="print JSON")
    info.set_defaults(func=_info)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
