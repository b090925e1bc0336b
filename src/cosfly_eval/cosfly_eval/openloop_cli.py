"""``cosfly-openloop``: the paper's open-loop tables for several policies on the same windows.

The held-out windows come from privileged-expert rollouts of the given suite episodes,
rendered once (``openloop.expert_rollout_samples``); every ENTRY
(``LABEL=POLICY[,checkpoint=PATH][,think=1]``) answers all of them. Writes
``OUT/openloop.json`` (per policy, split and grade) and ``OUT/openloop.md`` (one table per
split in the paper's layout, plus the window counts per grade).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from cosfly_eval.entries import parse_suites, split_entry
from cosfly_eval.openloop import OpenLoopSample, evaluate_policy, openloop_table

LEARNED = ("cosfly-vla", "openvla-style")
POLICIES = (*LEARNED, "servo")


@dataclass
class Entry:
    label: str
    policy: str
    options: dict = field(default_factory=dict)

    @staticmethod
    def parse(text: str) -> Entry:
        label, policy, options = split_entry(text, POLICIES)
        entry = Entry(label, policy)
        for key, value in options:
            if key == "checkpoint" and value and policy in LEARNED:
                entry.options["checkpoint"] = value
            elif key == "think" and value in ("0", "1") and policy == "cosfly-vla":
                entry.options["think"] = value == "1"
            else:
                raise ValueError(f"entry {text!r}: bad option {key}={value!r} (checkpoint=PATH "
                                 "for learned policies, think=0|1 for cosfly-vla)")  # fmt: skip
        return entry


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cosfly-openloop",
        description="Open-loop ADE / First DE / Final DE / IoU / centre px / Vis F1 of several "
        "policies on windows cut from privileged-expert rollouts of suite episodes.",
        epilog="example:\n  cosfly-openloop --out runs/openloop --suite seen-test=seen-test-0000 "
        "\\\n      shipped=cosfly-vla servo=servo "
        "'sft-natural=cosfly-vla,checkpoint=runs/train/sft-natural/checkpoint'",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("entries", nargs="+", metavar="ENTRY",
                   help="LABEL=POLICY[,checkpoint=PATH][,think=0|1]")  # fmt: skip
    p.add_argument("--suite", action="append", required=True, metavar="SUITE=IDS",
                   help="a suite and its comma-separated episode ids (repeatable)")  # fmt: skip
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--seed", type=int, default=0, help="policy seed (flow noise)")
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    return p


def collect_samples(suites: dict[str, list[str]], progress: bool = True) -> list[OpenLoopSample]:
    from cosfly_sim.env import TrackingEnv
    from cosfly_sim.suites import load_suite

    from cosfly_eval.openloop import expert_rollout_samples

    specs = {}  # checked before the simulator starts
    for name, ids in suites.items():
        suite = {e.episode_id: e for e in load_suite(name).episodes}
        missing = [i for i in ids if i not in suite]
        if missing:
            raise ValueError(f"--suite {name}: unknown episode id(s) {', '.join(missing)}")
        specs[name] = [suite[i] for i in ids]
    samples: list[OpenLoopSample] = []
    env = TrackingEnv(render=True)
    try:
        for name, episodes in specs.items():
            for spec in tqdm(episodes, desc=f"expert rollouts {name}", unit="ep",
                             disable=not progress):  # fmt: skip
                samples += expert_rollout_samples(env, spec, split=name)
    finally:
        env.close()
    return samples


def grade_counts(samples: list[OpenLoopSample]) -> dict[str, dict[str, int]]:
    counts: dict[str, dict[str, int]] = {}
    for s in samples:
        counts.setdefault(s.split, {}).setdefault(s.grade, 0)
        counts[s.split][s.grade] += 1
    return counts


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    try:
        entries = [Entry.parse(e) for e in args.entries]
        suites = parse_suites(args.suite)
        import torch

        torch.set_num_threads(max(1, args.threads))
        samples = collect_samples(suites)
    except ValueError as exc:
        print(f"cosfly-openloop: error: {exc}", file=sys.stderr)
        return 2
    from cosfly_policy.policies import make_policy

    results = []
    for entry in entries:
        seeded = {"seed": args.seed} if entry.policy in LEARNED else {}
        policy = make_policy(entry.policy, **seeded, **entry.options)
        result = evaluate_policy(policy, samples)
        result["policy"] = entry.label
        results.append(result)
        print(f"[openloop] {entry.label}: ADE {result['all']['ade']}", flush=True)
    counts = grade_counts(samples)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "openloop.json").write_text(
        json.dumps({"windows": counts, "results": results}, indent=2) + "\n"
    )
    lines = []
    for split in suites:
        c = counts.get(split, {})
        lines += [f"### {split}", "",
                  f"Windows: {sum(c.values())} (Easy {c.get('Easy', 0)}, Medium "
                  f"{c.get('Medium', 0)}, Hard {c.get('Hard', 0)}) from {len(suites[split])} "
                  "expert rollouts.", "", openloop_table(results, split)]  # fmt: skip
    (args.out / "openloop.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
