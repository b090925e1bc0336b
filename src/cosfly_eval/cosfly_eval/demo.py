"""``scripts/demo``: fly one seen-test episode with the shipped policy, record it, score it.

The shipped policy is the trained CosFly-VLA checkpoint when the package carries one
(``cosfly_policy/checkpoints/default``); until then the demo flies the privileged expert
(the reference every other policy is scored against) and says so. ``--policy servo`` flies
the visual-servo baseline instead. Everything goes through the real ROS graph (``scripts/benchmark``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def shipped_policy() -> tuple[str, str]:
    """(policy id, why) for the demo's default."""
    from cosfly_policy.policies import default_checkpoint

    path = default_checkpoint("cosfly-vla")
    if (path / "config.json").is_file():
        return "cosfly-vla", (
            "the shipped CosFly-VLA checkpoint (v3: DAgger over the pursuit prior); its "
            "closed-loop figures and limits: docs/model-card.md"
        )
    return (
        "expert",
        "no trained CosFly-VLA checkpoint is shipped yet, so the privileged expert flies",
    )


def first_easy_episode(suite_name: str) -> str:
    from cosfly_sim.suites import load_suite

    suite = load_suite(suite_name)
    easy = [e for e in suite.episodes if e.difficulty == "Easy"]
    return (easy or suite.episodes)[0].episode_id


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="scripts/demo",
        description="Fly one seen-test tracking episode with the shipped policy through the "
        "ROS graph, record it to a rosbag2 bag, print its metrics and write its plots.",
    )
    parser.add_argument(
        "--policy",
        default="",
        help="override the policy (cosfly-vla, openvla-style, servo, pursuit, expert)",
    )
    parser.add_argument("--suite", default="seen-test", help="suite (default seen-test)")
    parser.add_argument(
        "--episode", default="", help="episode id (default: the suite's first Easy episode)"
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="output folder (default runs/demo-<time>)"
    )
    args = parser.parse_args(argv)

    policy, why = (args.policy, "chosen with --policy") if args.policy else shipped_policy()
    episode = args.episode or first_easy_episode(args.suite)
    out = args.out or Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S")
    print(f"[demo] policy: {policy} ({why})")
    print(f"[demo] episode: {episode} of {args.suite}; output: {out}")

    from cosfly_eval import benchmark

    code = benchmark.main(
        ["--suite", args.suite, "--policy", policy, "--episode-ids", episode, "--out", str(out)]
    )
    report_md = out / "report.md"
    if report_md.exists():
        print()
        print(report_md.read_text())
    plots = sorted((out / "plots").glob("*.png")) if (out / "plots").exists() else []
    for plot in plots:
        print(f"[demo] plot: {plot}")
    bags = sorted((out / "seed-0" / "bags").glob("**/metadata.yaml"))
    if bags:
        print(f"[demo] bag: {bags[0].parent} (mcap; opens in Foxglove)")
    return code


if __name__ == "__main__":
    sys.exit(main())
