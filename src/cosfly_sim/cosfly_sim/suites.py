"""Episode suites: versioned JSON files of graded EpisodeSpecs, their validation, and the
parallel generator that fills per-grade quotas from expert rollouts.

Shipped suites live in the package (``cosfly_sim/suites/*.json``) and are found with
importlib.resources; ``load_suite`` takes a shipped name or a path.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from .episode import GRADES, EpisodeSpec, grade, spec_problems
from .generation import MAX_OCC_RATE, Graded, grade_candidate

SUITE_FORMAT = "cosfly-suite"
SUITE_VERSION = 1
SHIPPED = (
    "seen-test",
    "unseen-test",
    "unseen-val",
    "train",
    "train-mixed",
    "train-sides",
    "train-random",
    "rl",
)


@dataclass
class Suite:
    name: str
    version: int
    episodes: list[EpisodeSpec]
    meta: dict = field(default_factory=dict)

    def get(self, episode_id: str) -> EpisodeSpec:
        for ep in self.episodes:
            if ep.episode_id == episode_id:
                return ep
        raise KeyError(f"episode {episode_id!r} is not in suite {self.name!r}")

    def ids(self) -> list[str]:
        return [ep.episode_id for ep in self.episodes]

    def split(self, suite: str) -> list[EpisodeSpec]:
        """Episodes whose ``suite`` field is ``suite`` (e.g. "rl-train" inside "rl")."""
        return [ep for ep in self.episodes if ep.suite == suite]

    def by_grade(self) -> dict[str, list[EpisodeSpec]]:
        return {g: [ep for ep in self.episodes if ep.difficulty == g] for g in GRADES}

    def to_dict(self) -> dict:
        return {
            "format": SUITE_FORMAT,
            "version": self.version,
            "name": self.name,
            "meta": self.meta,
            "episodes": [ep.to_dict() for ep in self.episodes],
        }

    def save(self, path: str | Path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), separators=(",", ":")))


def shipped_path(name: str) -> Path:
    return Path(str(resources.files("cosfly_sim") / "suites" / f"{name}.json"))


def resolve(name_or_file: str | Path) -> Path:
    text = str(name_or_file)
    if text in SHIPPED:
        return shipped_path(text)
    path = Path(text)
    if not path.exists():
        raise FileNotFoundError(
            f"no suite named {text!r} (shipped: {', '.join(SHIPPED)}) and no such file"
        )
    return path


def suite_problems(data: object, source: str = "suite") -> list[str]:
    """Every problem of a parsed suite file, each naming the episode and the field."""
    if not isinstance(data, dict):
        return [f"{source}: top level must be an object"]
    out = []
    if data.get("format") != SUITE_FORMAT:
        out.append(f"{source}: format: must be {SUITE_FORMAT!r}")
    if data.get("version") != SUITE_VERSION:
        out.append(f"{source}: version: must be {SUITE_VERSION}, got {data.get('version')!r}")
    if not isinstance(data.get("name"), str) or not data.get("name"):
        out.append(f"{source}: name: must be a non-empty string")
    episodes = data.get("episodes")
    if not isinstance(episodes, list) or not episodes:
        return [*out, f"{source}: episodes: must be a non-empty list"]
    seen: set[str] = set()
    for i, ep in enumerate(episodes):
        if not isinstance(ep, dict):
            out.append(f"episode #{i}: not an object")
            continue
        problems = spec_problems(ep)
        out += problems
        eid = ep.get("episode_id", f"#{i}")
        if eid in seen:
            out.append(f"{eid}: episode_id: duplicate")
        seen.add(eid)
        if problems:
            continue
        occ = ep.get("occ_rate", 0.0)
        if ep.get("difficulty"):
            if occ > MAX_OCC_RATE:
                out.append(f"{eid}: occ_rate: {occ} is over the {MAX_OCC_RATE} drop threshold")
            elif grade(occ) != ep["difficulty"]:
                out.append(
                    f"{eid}: difficulty: {ep['difficulty']!r} does not match occ_rate {occ} ({grade(occ)})"
                )
    return out


def validate_suite(path: str | Path) -> list[str]:
    """Problems of a suite file (empty list: valid)."""
    path = resolve(path)
    try:
        data = json.loads(Path(path).read_text())
    except json.JSONDecodeError as err:
        return [f"{path}: not valid JSON: {err}"]
    return suite_problems(data, str(path))


def load_suite(name_or_file: str | Path) -> Suite:
    """A shipped suite by name ("seen-test", "unseen-test", "train", "rl") or a file."""
    path = resolve(name_or_file)
    data = json.loads(Path(path).read_text())
    problems = suite_problems(data, str(path))
    if problems:
        raise ValueError(f"invalid suite {path}: " + "; ".join(problems[:10]))
    episodes = [EpisodeSpec.from_dict(ep) for ep in data["episodes"]]
    return Suite(data["name"], data["version"], episodes, data.get("meta", {}))


# --- generation ------------------------------------------------------------------------
@dataclass(frozen=True)
class Task:
    suite: str
    family: str
    map_seed: int
    seed: int
    planned_frames: int = 180
    route_choices: int = 1
    needed: tuple[str, ...] = GRADES


def _grade_tasks(tasks: list[Task]) -> list[tuple[Task, Graded]]:
    """Worker: grade tasks in order, reusing the loaded map between tasks on the same map."""
    from .env import TrackingEnv

    env = TrackingEnv(render=False)
    out = []
    try:
        for task in tasks:
            t0 = time.process_time()
            graded = grade_candidate(
                env,
                task.suite,
                task.family,
                task.map_seed,
                task.seed,
                task.planned_frames,
                task.route_choices,
                task.needed,
            )
            graded.seconds = time.process_time() - t0
            out.append((task, graded))
    finally:
        env.close()
    return out


def grade_all(
    tasks: list[Task], workers: int = 0, progress: bool = True, desc: str = "grading"
) -> list[tuple[Task, Graded]]:
    """Grade tasks in parallel; results come back in task order (deterministic)."""
    from tqdm import tqdm

    workers = workers or max(1, os.cpu_count() or 1)
    # Group consecutive tasks of one map into chunks so a worker builds each map once.
    chunks: list[list[Task]] = []
    for task in tasks:
        if (
            chunks
            and (chunks[-1][-1].family, chunks[-1][-1].map_seed) == (task.family, task.map_seed)
            and len(chunks[-1]) < 4
        ):
            chunks[-1].append(task)
        else:
            chunks.append([task])
    results: list[tuple[Task, Graded]] = []
    bar = tqdm(total=len(tasks), desc=desc, disable=not progress, leave=False)
    if workers == 1:
        for chunk in chunks:
            results += _grade_tasks(chunk)
            bar.update(len(chunk))
    else:
        ctx = mp.get_context("spawn")
        with ctx.Pool(workers) as pool:
            for part in pool.imap(_grade_tasks, chunks):
                results += part
                bar.update(len(part))
    bar.close()
    return results


def candidate_tasks(
    suite: str,
    families: Iterable[str],
    map_seeds: Iterable[int],
    seeds: Iterable[int],
    biased: bool = False,
    needed: tuple[str, ...] = GRADES,
) -> list[Task]:
    """Candidates sorted by map, so workers reuse maps; seeds cycle over the maps.

    ``biased``: odd seeds (all seeds once Easy is no longer needed) pick the most
    occluder-exposed of 6 routes. ``needed``: grades still wanted (early stop)."""
    families, map_seeds = list(families), list(map_seeds)
    tasks = []
    for i, seed in enumerate(seeds):
        fam = families[i % len(families)]
        ms = map_seeds[(i // len(families)) % len(map_seeds)]
        hard_route = biased and (seed % 2 == 1 or "Easy" not in needed)
        tasks.append(
            Task(suite, fam, ms, seed, route_choices=6 if hard_route else 1, needed=tuple(needed))
        )
    return sorted(tasks, key=lambda t: (t.family, t.map_seed, t.seed))


def fill_quota(
    suite: str,
    family: str,
    map_seeds: list[int],
    quota: dict[str, int],
    first_seed: int = 0,
    batch: int = 32,
    max_candidates: int = 2000,
    workers: int = 0,
    progress: bool = True,
    biased: bool = False,
) -> tuple[list[EpisodeSpec], dict]:
    """Grade candidates (seed order) until every grade's quota is filled.

    Selection is by seed order inside each grade, so the result does not depend on the
    number of workers. Returns the kept specs (ids not yet assigned) and statistics."""
    kept: dict[str, list[tuple[int, EpisodeSpec]]] = {g: [] for g in GRADES}
    stats = {"candidates": 0, "dropped": 0, "reasons": {}, "cpu_seconds": 0.0}
    seed = first_seed
    from tqdm import tqdm

    bar = tqdm(total=sum(quota.values()), desc=f"{suite}/{family}", disable=not progress)
    while any(len(kept[g]) < n for g, n in quota.items()) and stats["candidates"] < max_candidates:
        seeds = range(seed, seed + batch)
        seed += batch
        needed = tuple(g for g in GRADES if len(kept[g]) < quota.get(g, 0))
        for task, graded in grade_all(
            candidate_tasks(suite, [family], map_seeds, seeds, biased, needed),
            workers,
            progress=False,
        ):
            stats["candidates"] += 1
            stats["cpu_seconds"] += graded.seconds
            if graded.spec is None:
                stats["dropped"] += 1
                key = (
                    graded.reason.split(" ")[0] + " " + graded.reason.split(" ")[1]
                    if " " in graded.reason
                    else graded.reason
                )
                stats["reasons"][key] = stats["reasons"].get(key, 0) + 1
                continue
            kept[graded.spec.difficulty].append((task.seed, graded.spec))
        bar.n = sum(min(len(kept[g]), n) for g, n in quota.items())
        bar.refresh()
    bar.close()
    out = []
    for g in GRADES:
        chosen = sorted(kept[g], key=lambda x: x[0])[: quota.get(g, 0)]
        out += [spec for _, spec in chosen]
    stats["filled"] = {g: min(len(kept[g]), quota.get(g, 0)) for g in GRADES}
    stats["available"] = {g: len(kept[g]) for g in GRADES}
    return out, stats


def number(specs: list[EpisodeSpec], prefix: str) -> list[EpisodeSpec]:
    """Assign ids prefix-0000, prefix-0001, ... in order."""
    for i, spec in enumerate(specs):
        spec.episode_id = f"{prefix}-{i:04d}"
        spec.suite = prefix
    return specs
