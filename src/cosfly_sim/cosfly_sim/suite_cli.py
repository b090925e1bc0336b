"""cosfly-suite: list map families, generate, build, validate and show episode suites.

cosfly-suite families
cosfly-suite generate --family downtown --seeds 0:40 --out runs/my-suite.json
cosfly-suite build seen-test            # regenerate a shipped suite from its recipe
cosfly-suite validate seen-test         # or a path
cosfly-suite show unseen-test
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

from .episode import GRADES, EpisodeSpec
from .suites import (
    SUITE_VERSION,
    Suite,
    candidate_tasks,
    fill_quota,
    grade_all,
    load_suite,
    number,
    shipped_path,
    validate_suite,
)
from .world.families import RANDOM_FAMILY, SEEN_FAMILY, UNSEEN_FAMILIES, family_names

SEEN_MAPS = list(range(8))  # downtown maps shared by train, seen-test (the seen distribution)
UNSEEN_MAPS = [100, 101, 102, 103]
VAL_MAPS = [200, 201, 202, 203]  # unseen families, maps and seeds disjoint from unseen-test
MIXED_MAPS = [300, 301, 302, 303, 304, 305, 306, 307]  # the training-only widened family
SIDES_MAPS = [400, 401, 402, 403, 404, 405, 406, 407]  # the training-only low-side family
RANDOM_MAPS = list(range(500, 524))  # the randomised family: each map draws its statistics
RL_MAPS = list(range(11))  # the paper's 11 RL maps, all of the seen family here


def unseen_recipe(
    suite: str, maps: list[int], per_grade: int, first_seed: int, max_candidates: int
) -> list[dict]:
    """One part per unseen family, ``per_grade`` episodes of each grade, seeds biased toward
    occlusion; each family's seeds start 1000 apart."""
    return [
        dict(suite=suite, family=fam, maps=maps, quota=(per_grade,) * 3,
             first_seed=first_seed + 1000 * i, biased=True, max_candidates=max_candidates)
        for i, fam in enumerate(UNSEEN_FAMILIES)
    ]  # fmt: skip


# The shipped suites. Quotas fill per grade in candidate-seed order; "natural" keeps every
# graded candidate of the seed range (drops collisions and occ_rate > 70%); "biased" gives
# odd seeds the most occluder-exposed of 6 routes (open unseen maps rarely make Hard
# episodes otherwise).
RECIPES: dict[str, list[dict]] = {
    "seen-test": [
        dict(
            suite="seen-test", family=SEEN_FAMILY, maps=SEEN_MAPS, quota=(34, 33, 33), first_seed=0
        )
    ],
    "unseen-test": unseen_recipe("unseen-test", UNSEEN_MAPS, 10, 10000, 384),
    # Development split for the unseen families: choices that generalisation needs (the
    # prior's geometry, teacher settings) are made here, so unseen-test stays untuned.
    "unseen-val": unseen_recipe("unseen-val", VAL_MAPS, 8, 60000, 256),
    "train": [
        dict(suite="train", family=SEEN_FAMILY, maps=SEEN_MAPS, natural=200, first_seed=20000)
    ],
    # Training data in which the open side of the walking line varies (families.py).
    "train-mixed": [
        dict(
            suite="train-mixed",
            family="downtown-mixed",
            maps=MIXED_MAPS,
            natural=96,
            first_seed=70000,
        )
    ],
    # Training data in which whole street sides are low-rise (families.py).
    "train-sides": [
        dict(
            suite="train-sides",
            family="downtown-sides",
            maps=SIDES_MAPS,
            natural=96,
            first_seed=80000,
        )
    ],
    # Training data on maps whose layout statistics are drawn per map (families.py).
    "train-random": [
        dict(
            suite="train-random",
            family=RANDOM_FAMILY,
            maps=RANDOM_MAPS,
            natural=144,
            first_seed=90000,
        )
    ],
    "rl": [
        dict(suite="rl-train", family=SEEN_FAMILY, maps=RL_MAPS, natural=440, first_seed=30000),
        dict(suite="rl-test", family=SEEN_FAMILY, maps=RL_MAPS, natural=110, first_seed=40000),
    ],
}


def parse_seeds(text: str) -> range:
    try:
        a, b = text.split(":")
        r = range(int(a), int(b))
    except ValueError as err:
        raise argparse.ArgumentTypeError(
            f"--seeds must look like A:B (half-open), got {text!r}"
        ) from err
    if len(r) == 0:
        raise argparse.ArgumentTypeError(f"--seeds {text!r} is empty")
    return r


def natural(
    suite: str, family: str, maps: list[int], seeds: range, workers: int
) -> tuple[list[EpisodeSpec], dict]:
    results = grade_all(
        candidate_tasks(suite, [family], maps, seeds), workers, desc=f"{suite}/{family}"
    )
    results.sort(key=lambda r: r[0].seed)
    kept = [g.spec for _, g in results if g.spec is not None]
    reasons = Counter(g.reason.split(" ")[0] for _, g in results if g.spec is None)
    stats = {
        "candidates": len(results),
        "dropped": len(results) - len(kept),
        "reasons": dict(reasons),
        "cpu_seconds": sum(g.seconds for _, g in results),
    }
    return kept, stats


def cmd_families(_args) -> int:
    print(",".join(family_names()))
    return 0


def cmd_generate(args) -> int:
    if args.family not in family_names():
        print(
            f"error: unknown family {args.family!r}; known: {', '.join(family_names())}",
            file=sys.stderr,
        )
        return 2
    maps = [int(m) for m in args.map_seeds.split(",")] if args.map_seeds else [0]
    t0 = time.time()
    specs, stats = natural(args.suite, args.family, maps, args.seeds, args.workers)
    number(specs, args.suite)
    stats["wall_seconds"] = round(time.time() - t0, 1)
    meta = {"command": " ".join(sys.argv[1:]), "family": args.family, "map_seeds": maps, **stats}
    Suite(args.suite, SUITE_VERSION, specs, meta).save(args.out)
    grades = Counter(s.difficulty for s in specs)
    print(
        f"wrote {len(specs)} episodes to {args.out} ({', '.join(f'{g} {grades.get(g, 0)}' for g in GRADES)}; "
        f"dropped {stats['dropped']} of {stats['candidates']}) in {stats['wall_seconds']} s"
    )
    return 0


def build(name: str, out: Path, workers: int) -> Suite:
    t0 = time.time()
    specs: list[EpisodeSpec] = []
    parts = []
    for part in RECIPES[name]:
        if "quota" in part:
            quota = dict(zip(GRADES, part["quota"], strict=True))
            got, stats = fill_quota(
                part["suite"],
                part["family"],
                part["maps"],
                quota,
                part["first_seed"],
                workers=workers,
                biased=part.get("biased", False),
                max_candidates=part.get("max_candidates", 2000),
            )
        else:
            seeds = range(part["first_seed"], part["first_seed"] + part["natural"])
            got, stats = natural(part["suite"], part["family"], part["maps"], seeds, workers)
        number(got, part["suite"])
        specs += got
        parts.append({k: v for k, v in part.items()} | {"stats": stats})
        print(
            f"  {part['suite']}/{part['family']}: {len(got)} episodes, {json.dumps(stats)}",
            flush=True,
        )
    if name in ("unseen-test", "unseen-val"):  # one id sequence over the three families
        number(specs, name)
    meta = {"recipe": parts, "wall_seconds": round(time.time() - t0, 1)}
    suite = Suite(name, SUITE_VERSION, specs, meta)
    suite.save(out)
    return suite


def cmd_build(args) -> int:
    names = list(RECIPES) if args.name == "all" else [args.name]
    for name in names:
        if name not in RECIPES:
            print(f"error: no recipe {name!r}; known: {', '.join(RECIPES)}, all", file=sys.stderr)
            return 2
        out = Path(args.out_dir) / f"{name}.json" if args.out_dir else shipped_path(name)
        print(f"building {name} -> {out}", flush=True)
        suite = build(name, out, args.workers)
        print(
            f"{name}: {len(suite.episodes)} episodes in {suite.meta['wall_seconds']} s", flush=True
        )
    return 0


def cmd_validate(args) -> int:
    try:
        problems = validate_suite(args.suite)
    except FileNotFoundError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    for p in problems:
        print(p)
    if problems:
        print(f"{len(problems)} problem(s)", file=sys.stderr)
        return 1
    print(f"{args.suite}: valid")
    return 0


def cmd_show(args) -> int:
    try:
        suite = load_suite(args.suite)
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"suite {suite.name} (version {suite.version}): {len(suite.episodes)} episodes")
    table = Counter((ep.suite, ep.map_family, ep.difficulty) for ep in suite.episodes)
    for (split, fam, g), n in sorted(table.items()):
        occ = [
            ep.occ_rate
            for ep in suite.episodes
            if (ep.suite, ep.map_family, ep.difficulty) == (split, fam, g)
        ]
        print(
            f"  {split:12s} {fam:10s} {g or '-':7s} {n:4d}  occ_rate {np.min(occ):.3f}-{np.max(occ):.3f}"
        )
    if args.episodes:
        for ep in suite.episodes:
            print(
                f"  {ep.episode_id}  {ep.map_family}/{ep.map_seed}  {ep.difficulty:6s} occ {ep.occ_rate:.3f} "
                f"streak {ep.occ_streak_s:4.1f}s  speed {ep.target_speed:.2f}  stops {len(ep.stops)}  {ep.prompt}"
            )
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="cosfly-suite",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="cmd", required=True)
    sub.add_parser(
        "families", help="print the map family names, comma-separated, seen family first"
    )
    g = sub.add_parser("generate", help="build, roll out the expert, grade, drop > 70%% occlusion")
    g.add_argument("--family", required=True, help=f"one of {', '.join(family_names())}")
    g.add_argument(
        "--seeds", required=True, type=parse_seeds, help="candidate seeds A:B (half-open)"
    )
    g.add_argument("--out", required=True, help="output JSON file")
    g.add_argument(
        "--suite", default="custom", help="suite name written into the episodes (default custom)"
    )
    g.add_argument(
        "--map-seeds", default="", help="comma-separated map seeds to cycle over (default 0)"
    )
    g.add_argument("--workers", type=int, default=0, help="worker processes (default: all cores)")
    b = sub.add_parser(
        "build", help="regenerate a shipped suite from its recipe (quotas per grade)"
    )
    b.add_argument("name", help=f"one of {', '.join(RECIPES)} or all")
    b.add_argument(
        "--out-dir", default="", help="write here instead of the package's suites folder"
    )
    b.add_argument("--workers", type=int, default=0, help="worker processes (default: all cores)")
    v = sub.add_parser(
        "validate", help="check a suite file; prints each problem with episode and field"
    )
    v.add_argument("suite", help="shipped name or path")
    s = sub.add_parser("show", help="summarise a suite")
    s.add_argument("suite", help="shipped name or path")
    s.add_argument("--episodes", action="store_true", help="list every episode")
    args = parser.parse_args(argv)
    return {
        "families": cmd_families,
        "generate": cmd_generate,
        "build": cmd_build,
        "validate": cmd_validate,
        "show": cmd_show,
    }[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
