#!/usr/bin/env python3
"""Soak: many consecutive benchmark episodes through one bridge, tracker and recorder.

Flies N episodes in one run of the real ROS graph (the same processes for all of them),
samples the resident memory of each node process (with its children) after the first
episode has ended and after the last, and scores the bags. Goals (DESIGN.md section 7 and
issue 5): memory growth under 10% per node and no episode lost.

    bench/soak.py [--episodes 50] [--policy servo] [--suite seen-test] [--out DIR] [--json]

Run it inside the environment (scripts/run bench/soak.py ...).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import psutil
from tqdm import tqdm

from cosfly_eval import benchmark


def tree_rss_mb(proc) -> float:
    """Resident memory of a process and its children (``ros2 run`` execs the node, but a
    node may spawn helpers)."""
    try:
        root = psutil.Process(proc.pid)
        procs = [root, *root.children(recursive=True)]
        return sum(p.memory_info().rss for p in procs) / 1e6
    except psutil.NoSuchProcess:
        return float("nan")


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--policy", default="servo", choices=benchmark.POLICIES)
    parser.add_argument("--suite", default="seen-test")
    parser.add_argument("--out", type=Path, default=None, help="keep bags and report here")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    opts = parser.parse_args()

    out = opts.out or Path(tempfile.mkdtemp(prefix="cosfly-soak-"))
    args = benchmark.build_parser().parse_args(
        [
            "--suite",
            opts.suite,
            "--policy",
            opts.policy,
            "--episodes",
            str(opts.episodes),
            "--out",
            str(out),
            "--no-plots",
        ]
    )
    episode_ids = benchmark.select_episodes(args)
    run = benchmark.Run(0, episode_ids, out / "seed-0")
    samples: dict[str, dict[str, float]] = {"first": {}, "last": {}}

    def on_tick(processes, finished) -> None:
        done = len(finished & set(episode_ids))
        label = "first" if done >= 1 and not samples["first"] else None
        if done >= len(episode_ids) - 1 and done >= 2:
            label = "last"  # keeps updating until the final episode ends
        if label:
            # A node that already exited (the bridge ends with its last episode) keeps its
            # previous sample rather than reading as a zero-size zombie.
            alive = {name: tree_rss_mb(p) for name, p in processes.items() if p.poll() is None}
            samples[label] = {**samples[label], **alive}

    with tqdm(total=len(episode_ids), unit="episode", desc="soak") as bar:
        benchmark.fly(run, args, bar, on_tick=on_tick)
    benchmark.evaluate(out, [run], plots=False)
    report = json.loads((out / "report.json").read_text())
    valid = sum(1 for e in report["episodes"] if e["valid"])
    growth = {
        name: round(100.0 * (samples["last"][name] / samples["first"][name] - 1.0), 1)
        for name in samples["first"]
        if name in samples["last"]
    }
    figures = {
        "episodes": len(episode_ids),
        "episodes_scored": valid,
        "episodes_lost": len(episode_ids) - valid,
        "rss_first_mb": {k: round(v, 1) for k, v in samples["first"].items()},
        "rss_last_mb": {k: round(v, 1) for k, v in samples["last"].items()},
        "rss_growth_pct": growth,
        "goal": "growth < 10% per node, no episode lost",
        "out": str(out),
    }
    print(json.dumps(figures) if opts.json else json.dumps(figures, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
