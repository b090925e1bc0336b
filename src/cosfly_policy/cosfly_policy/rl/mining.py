"""Failure mining: draw RL start conditions more often from where the policy fails.

Each start condition (an episode id) carries a failure score in [0, 1]: an exponential
average of the failure rate of its online rollouts (a group's K members scored at once),
seeded from a closed-loop result file (``cosfly-closedloop --json``: an episode with
``sr`` false starts at 1, a success at 0) and 0 where nothing is known yet. Of each
iteration's groups a share ``mining`` is drawn in proportion to the scores (without
replacement where there are enough scored episodes), the rest uniformly, so every start
condition keeps a chance and a newly found failure joins the mined pool.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

EMA = 0.5  # weight of the newest group's failure rate in a score


class FailureMiner:
    def __init__(self, episode_ids: Sequence[str], share: float = 0.0) -> None:
        if not 0.0 <= share <= 1.0:
            raise ValueError(f"mining share must be in [0, 1], got {share}")
        self.ids = list(episode_ids)
        self.share = share
        self.scores: dict[str, float] = {}

    def seed_from_results(self, path: str | Path) -> int:
        """Scores from a closed-loop result file; returns how many ids it scored. (Read
        here rather than with cosfly_eval.report.load_results: the policy package does not
        import the evaluator above it.)"""
        try:
            doc = json.loads(Path(path).read_text())
            rows = doc["episodes"] if isinstance(doc, dict) else doc
            known = set(self.ids)
            seeded = {
                str(r["episode_id"]): 0.0 if r["sr"] else 1.0
                for r in rows
                if r.get("valid", True) and str(r["episode_id"]) in known
            }
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"mining_init {path}: not a closed-loop result file ({exc})") from exc
        self.scores.update(seeded)
        return len(seeded)

    def observe(self, episode_id: str, successes: Sequence[bool]) -> None:
        """One group's online rollouts from ``episode_id``."""
        if not successes:
            return
        rate = 1.0 - float(np.mean([bool(s) for s in successes]))
        old = self.scores.get(episode_id)
        self.scores[episode_id] = rate if old is None else (1 - EMA) * old + EMA * rate

    def pick(self, rng: np.random.Generator, n: int) -> list[int]:
        """``n`` indices into ``episode_ids`` for one iteration's groups."""
        total = len(self.ids)
        weights = np.array([self.scores.get(i, 0.0) for i in self.ids])
        n_mined = int(round(self.share * n)) if weights.sum() > 0 else 0
        mined: list[int] = []
        if n_mined:
            p = weights / weights.sum()
            replace = int(np.count_nonzero(weights)) < n_mined
            mined = [int(i) for i in rng.choice(total, size=n_mined, replace=replace, p=p)]
        rest = rng.choice(total, size=n - n_mined, replace=total < n - n_mined)
        return mined + [int(i) for i in rest]

    def state(self) -> dict[str, float]:
        return dict(self.scores)

    def load_state(self, scores: dict[str, float]) -> None:
        self.scores = {str(k): float(v) for k, v in scores.items()}
