"""Closed-loop evaluation: bags (or live messages) -> per-episode results.

``evaluate_bags(paths)`` reads bag folders, recorder output folders with many segments, or
anything above them (``bag_io.find_bags``), splits and pairs the episodes
(``episodes.assemble``) and scores each with ``metrics.evaluate_series``. Expected faults
(unreadable or unclosed bags, wrong topic types) become ``errors`` naming the file; episodes
that cannot be scored become invalid results with a reason; the rest are still scored.

``LiveEvaluator`` does the same incrementally for the evaluator node.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from cosfly_sim.topics import (
    TOPIC_IMAGE,
    TOPIC_OUTPUT,
    TOPIC_PATH,
    TOPIC_POSE,
    TOPIC_STATUS,
    TOPIC_TRUTH,
)
from tqdm import tqdm

from cosfly_eval.bag_io import BagError, find_bags, find_unclosed, iter_messages
from cosfly_eval.episodes import (
    COLLISION,
    EVAL_TOPICS,
    Episode,
    Record,
    assemble,
    record_from_msg,
)
from cosfly_eval.metrics import evaluate_series

log = logging.getLogger(__name__)

EXPECTED_TYPES = {
    TOPIC_STATUS: "cosfly_msgs/msg/EpisodeStatus",
    TOPIC_TRUTH: "cosfly_msgs/msg/TargetTruth",
    TOPIC_POSE: "geometry_msgs/msg/PoseStamped",
    TOPIC_PATH: "nav_msgs/msg/Path",
    TOPIC_OUTPUT: "cosfly_msgs/msg/TrackerOutput",
}

METRIC_FIELDS = ("sr", "tcr", "atf", "ade", "derr", "occ_rate", "occ_streak_s")


@dataclass
class EpisodeResult:
    """One row of report.json; the first fields are DESIGN.md section 9's schema, in order.
    Metrics are None for invalid episodes."""

    episode_id: str
    suite: str
    difficulty: str
    valid: bool
    reason: str
    sr: bool | None
    tcr: float | None
    atf: int | None
    ade: float | None
    derr: float | None
    occ_rate: float | None
    occ_streak_s: float | None
    collision: bool
    frames: int
    steps: int
    # Beyond the schema (appended, never renamed):
    policy: str = ""
    run: str = ""
    expert_occ_rate: float = 0.0
    map_family: str = ""
    map_seed: int = 0
    planned_frames: int = 0
    note: str = ""

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> EpisodeResult:
        known = EpisodeResult.__dataclass_fields__
        return EpisodeResult(**{k: v for k, v in d.items() if k in known})


def score_episode(ep: Episode, run: str = "") -> EpisodeResult:
    """Metrics of one assembled episode (invalid ones keep their reason)."""
    last = ep.last
    end = ep.terminal
    frames = len({t.frame for t in ep.truths})
    result = EpisodeResult(
        episode_id=ep.episode_id,
        suite=last.suite,
        difficulty=last.difficulty,
        valid=False,
        reason=ep.reason,
        sr=None,
        tcr=None,
        atf=None,
        ade=None,
        derr=None,
        occ_rate=None,
        occ_streak_s=None,
        collision=bool(end is not None and end.state == COLLISION),
        frames=frames,
        steps=int(last.step),
        policy=ep.policy,
        run=run,
        expert_occ_rate=round(float(last.occ_rate), 6),
        map_family=last.map_family,
        map_seed=int(last.map_seed),
        planned_frames=int(last.planned_frames),
        note=ep.note,
    )
    if ep.series is None or ep.reason:
        return result
    m = evaluate_series(ep.series)
    for name in METRIC_FIELDS:
        setattr(result, name, getattr(m, name))
    result.valid = True
    result.collision, result.frames, result.steps = m.collision, m.frames, m.steps
    return result


@dataclass
class Evaluation:
    results: list[EpisodeResult] = field(default_factory=list)
    episodes: list[Episode] = field(default_factory=list)  # same order as results
    errors: list[str] = field(default_factory=list)  # one line per unreadable input
    orphans: Counter = field(default_factory=Counter)  # records outside every episode
    bags: list[Path] = field(default_factory=list)


def discover(paths: Sequence[Path | str]) -> tuple[list[Path], list[str]]:
    """Closed bag folders at or under ``paths`` and one error line per input problem."""
    bags: list[Path] = []
    errors: list[str] = []
    for p in paths:
        try:
            found = find_bags(p)
        except BagError as err:
            errors.append(str(err))
            continue
        unclosed = find_unclosed(p) if Path(p).is_dir() else []
        errors += [
            f"{u}: unclosed bag segment (no metadata.yaml); restore it with `cosfly-bag recover {u}`"
            for u in unclosed
        ]
        if not found and not unclosed:
            errors.append(f"{p}: no rosbag2 bag (folder with metadata.yaml) found")
        bags += [b for b in found if b not in bags]
    return bags, errors


def read_bag(bag: Path, skip_images: bool = True) -> tuple[list[Record], list[str]]:
    """Records of one bag and its problems. A bag that breaks mid-read keeps what was read
    before the break (the episode checks then see the gap)."""
    topics = EVAL_TOPICS if skip_images else (*EVAL_TOPICS, TOPIC_IMAGE)
    records: list[Record] = []
    errors: list[str] = []
    wrong_type: set[str] = set()
    try:
        for m in iter_messages(bag, topics=topics, skip_images=skip_images):
            expected = EXPECTED_TYPES.get(m.topic)
            if expected is None:
                continue  # camera images: read (payload included) but not needed
            if m.msgtype != expected:
                if m.topic not in wrong_type:
                    wrong_type.add(m.topic)
                    errors.append(
                        f"{bag}: topic {m.topic} has type {m.msgtype}, expected {expected}; ignored"
                    )
                continue
            try:
                rec = record_from_msg(m.topic, m.msg, m.timestamp)
            except (AttributeError, TypeError, ValueError, IndexError) as err:
                errors.append(f"{bag}: malformed {m.topic} message at {m.timestamp} ns: {err}")
                continue
            if rec is not None:
                records.append(rec)
    except BagError as err:
        errors.append(str(err))
    return records, errors


def evaluate_records(records: list[Record], run: str = "") -> Evaluation:
    episodes, orphans = assemble(records)
    return Evaluation(
        results=[score_episode(ep, run) for ep in episodes], episodes=episodes, orphans=orphans
    )


def evaluate_bags(
    paths: Sequence[Path | str], skip_images: bool = True, run: str = "", progress: bool = False
) -> Evaluation:
    """Evaluate every episode found in the bags at or under ``paths``.

    Messages are assembled into episodes per recording (a recorder's output folder, the
    segment's grandparent: ``rec-*/<episode>/seg-*``): recordings of node graphs that ran at
    the same time (``scripts/benchmark --workers``) overlap in time and must not mix."""
    bags, errors = discover(paths)
    recordings: dict[Path, list[Record]] = {}
    for bag in tqdm(bags, desc="reading bags", unit="bag", disable=not progress, leave=False):
        recs, errs = read_bag(bag, skip_images)
        recordings.setdefault(bag.parent.parent, []).extend(recs)
        errors += errs
    evaluation = Evaluation()
    kept: dict[str, tuple[int, Path]] = {}  # episode id -> (index in results, recording)
    for folder, records in recordings.items():
        part = evaluate_records(records, run)
        evaluation.orphans.update(part.orphans)
        for result, episode in zip(part.results, part.episodes, strict=True):
            i, first = kept.get(result.episode_id, (None, folder))
            if i is None or first == folder:  # one recording flying an id twice: two rows
                kept[result.episode_id] = (len(evaluation.results), folder)
                evaluation.results.append(result)
                evaluation.episodes.append(episode)
                continue
            # Flown again in another recording (a resumed benchmark re-flies what was not
            # scored): one row, the valid recording over an invalid one, else the later.
            old = evaluation.results[i]
            if result.valid or not old.valid:
                evaluation.results[i], evaluation.episodes[i] = result, episode
            log.info("%s: recorded more than once; kept the %s recording (now reading %s)",
                     result.episode_id, "valid" if evaluation.results[i].valid else "last",
                     folder)  # fmt: skip
    evaluation.errors = errors
    evaluation.bags = bags
    if not evaluation.results and bags and not errors:
        evaluation.errors.append(
            f"{', '.join(map(str, paths))}: no EpisodeStatus messages ({TOPIC_STATUS}), so no episodes"
        )
    return evaluation


# ---------------------------------------------------------------------------------------
# Live (the evaluator node's core)


class LiveEvaluator:
    """Collects contract messages as they arrive and scores each episode once it ended.

    An episode is scored when its terminal status arrived and either every executed frame's
    truth is in, or ``grace_s`` of receive time passed (late messages of other publishers).
    Scored episodes' records are dropped; so are unclaimed records older than ``keep_s``,
    and a run without news for ``keep_s`` is scored as invalid (never ended).
    """

    def __init__(self, grace_s: float = 1.0, keep_s: float = 300.0, run: str = ""):
        self.grace_ns = int(grace_s * 1e9)
        self.keep_ns = int(keep_s * 1e9)
        self.run = run
        self.records: list[Record] = []
        self.scored = 0

    def add(self, topic: str, msg: Any, log_ns: int) -> None:
        """Take one message (``log_ns``: receive time, monotonic across episodes)."""
        rec = record_from_msg(topic, msg, log_ns)
        if rec is not None:
            self.records.append(rec)

    def poll(self, now_ns: int) -> list[tuple[EpisodeResult, Episode]]:
        """Score the episodes that are ready; returns them in order of their end."""
        episodes, _ = assemble(self.records)
        ready = []
        for ep in episodes:
            end = ep.terminal
            if end is None:
                # A run silent for keep_s (its sim died without ABORTED) is reported invalid
                # ("never ended") and dropped, so memory stays bounded.
                if now_ns - ep.log_range()[1] >= self.keep_ns:
                    ready.append(ep)
                continue
            # Topics arrive independently: wait for every frame's truth and pose, and the path.
            want = min(end.frame, ep.planned_frames)
            have_truth = len({t.frame for t in ep.truths})
            have_pose = len({p.stamp_ns for p in ep.poses})
            complete = have_truth >= want and have_pose >= want and bool(ep.paths)
            if complete or now_ns - end.log_ns >= self.grace_ns:
                ready.append(ep)
        if not ready:
            self._prune(episodes, now_ns)
            return []
        done_ids = set()
        out = []
        for ep in sorted(ready, key=lambda e: e.log_range()[1]):
            out.append((score_episode(ep, self.run), ep))
            done_ids |= self._consumed(ep)
        self.records = [r for r in self.records if id(r) not in done_ids]
        self.scored += len(out)
        self._prune(episodes, now_ns)
        return out

    @staticmethod
    def _consumed(ep: Episode) -> set[int]:
        """Records to drop with a scored run: its statuses, its tracker outputs and what its
        series used (truth per frame, matched poses, the chosen path and exact repeats of
        it). Everything else paired to it stays: on a restarted clock the next run's first
        frames fit this run too until the next run's statuses are in (a busy subscriber
        may even take them before this run's end), and so may the next run's latched
        path. Leftovers age out after ``keep_s``."""
        drop = {id(r) for r in (*ep.statuses, *ep.outputs, *ep.used)}
        if ep.path is not None:
            chosen = ep.path
            drop |= {
                id(p)
                for p in ep.paths
                if p.log_ns == chosen.log_ns and np.array_equal(p.poses, chosen.poses)
            }
        if not ep.used:
            # Scored invalid, nothing used: a stale run (silent for keep_s) takes all that
            # was paired to it; an ended one what came before its end.
            end_log = ep.log_range()[1] if ep.terminal is not None else math.inf
            drop |= {id(r) for r in (*ep.truths, *ep.poses, *ep.paths) if r.log_ns <= end_log}
        return drop

    def _prune(self, episodes: list[Episode], now_ns: int) -> None:
        claimed = {
            id(r)
            for ep in episodes
            for r in (*ep.statuses, *ep.truths, *ep.poses, *ep.paths, *ep.outputs)
        }
        cutoff = now_ns - self.keep_ns
        self.records = [r for r in self.records if id(r) in claimed or r.log_ns >= cutoff]


def metrics_line(r: EpisodeResult) -> str:
    """One log line per episode."""
    if not r.valid:
        return f"{r.episode_id} [{r.suite} {r.difficulty or '-'}] INVALID: {r.reason}"

    def f(x: float) -> str:
        return "nan" if x is None or not math.isfinite(x) else f"{x:.2f}"

    return (
        f"{r.episode_id} [{r.suite} {r.difficulty or '-'}] sr={'yes' if r.sr else 'no'} "
        f"tcr={f(r.tcr)} atf={r.atf} ade={f(r.ade)} derr={f(r.derr)} occ_rate={f(r.occ_rate)} "
        f"occ_streak_s={f(r.occ_streak_s)} collision={'yes' if r.collision else 'no'} "
        f"frames={r.frames} steps={r.steps}" + (f" ({r.note})" if r.note else "")
    )
