"""report.json, CSV and Markdown tables from per-episode results.

report.json (DESIGN.md section 9)::

    {"episodes": [{episode_id, suite, difficulty, valid, reason, sr, tcr, atf, ade, derr,
                   occ_rate, occ_streak_s, collision, frames, steps, <extras>}],
     "aggregate": {"all": STATS,
                   "splits": {SPLIT: {"all": STATS, "Easy": STATS, "Medium": STATS, "Hard": STATS}},
                   "policies": {POLICY: {"all": STATS, "splits": {...as above...}}},
                   "runs": {RUN: STATS}, "across_runs": {...}   # with several runs/seeds
                   "bootstrap": {"resamples", "seed", "level"}},
     "errors": [one line per unreadable input]}

STATS = {"episodes", "valid", "sr", "tcr", "atf", "ade", "derr", "occ_rate", "occ_streak_s",
"collision_rate", "ci": {metric: [lo, hi]}}: means over the valid episodes (sr and tcr as
fractions 0-1, atf in decision steps, ade/derr in m, occ_streak_s in s) with percentile
bootstrap confidence intervals over episodes. Invalid episodes count in "episodes" only.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from cosfly_eval.evaluator import EpisodeResult
from cosfly_eval.metrics import GRADES

SCHEMA_FIELDS = (
    "episode_id", "suite", "difficulty", "valid", "reason", "sr", "tcr", "atf", "ade",
    "derr", "occ_rate", "occ_streak_s", "collision", "frames", "steps",
)  # fmt: skip
AGG_METRICS = ("sr", "tcr", "atf", "ade", "derr", "occ_rate", "occ_streak_s", "collision_rate")
CI_METRICS = ("sr", "tcr", "atf", "ade", "derr")
SPLIT_ORDER = ("seen-test", "unseen-test")


# ---------------------------------------------------------------------------------------
# Statistics


def bootstrap_ci(
    values: Sequence[float], resamples: int = 1000, seed: int = 0, level: float = 0.95
) -> tuple[float, float]:
    """Percentile bootstrap confidence interval of the mean of ``values`` (episodes are the
    resampling unit). Deterministic for a seed; (nan, nan) for no values."""
    x = np.asarray(values, dtype=np.float64)
    if x.size == 0:
        return (math.nan, math.nan)
    if x.size == 1 or np.all(x == x[0]):
        return (float(x[0]), float(x[0]))
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, x.size, size=(resamples, x.size))
    means = x[idx].mean(axis=1)
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(means, [alpha, 1.0 - alpha])
    return (float(lo), float(hi))


def _metric_values(results: Sequence[EpisodeResult], metric: str) -> list[float]:
    if metric == "collision_rate":
        return [float(r.collision) for r in results]
    return [float(getattr(r, metric)) for r in results]


def stats(results: Sequence[EpisodeResult], resamples: int = 1000, seed: int = 0) -> dict:
    """Means and bootstrap CIs over the valid results."""
    valid = [r for r in results if r.valid]
    out: dict = {"episodes": len(results), "valid": len(valid)}
    for m in AGG_METRICS:
        vals = _metric_values(valid, m)
        out[m] = float(np.mean(vals)) if vals else None
    out["ci"] = {}
    for m in CI_METRICS:
        lo, hi = bootstrap_ci(_metric_values(valid, m), resamples, seed)
        out["ci"][m] = None if math.isnan(lo) else [lo, hi]
    return out


def _split_key(name: str) -> tuple[int, str]:
    return (SPLIT_ORDER.index(name) if name in SPLIT_ORDER else len(SPLIT_ORDER), name)


def _by_split(results: Sequence[EpisodeResult], resamples: int, seed: int) -> dict:
    splits: dict = {}
    for split in sorted({r.suite for r in results}, key=_split_key):
        rs = [r for r in results if r.suite == split]
        entry = {"all": stats(rs, resamples, seed)}
        for grade in (*GRADES, ""):
            graded = [r for r in rs if r.difficulty == grade]
            if graded or grade in GRADES:
                entry[grade or "ungraded"] = stats(graded, resamples, seed)
        splits[split] = entry
    return splits


def aggregate(results: Sequence[EpisodeResult], resamples: int = 1000, seed: int = 0) -> dict:
    """The "aggregate" block of report.json (see module docstring)."""
    agg: dict = {
        "all": stats(results, resamples, seed),
        "splits": _by_split(results, resamples, seed),
        "policies": {},
        "bootstrap": {"resamples": resamples, "seed": seed, "level": 0.95},
    }
    for policy in sorted({r.policy for r in results}):
        rs = [r for r in results if r.policy == policy]
        agg["policies"][policy or "unknown"] = {
            "all": stats(rs, resamples, seed),
            "splits": _by_split(rs, resamples, seed),
        }
    runs = sorted({r.run for r in results})
    if len(runs) > 1:
        agg["runs"] = {
            run or "unnamed": stats([r for r in results if r.run == run], resamples, seed)
            for run in runs
        }
        agg["across_runs"] = across_runs(agg["runs"])
    return agg


def across_runs(per_run: dict) -> dict:
    """Mean and sample std over runs (seeds) of each run's mean metric."""
    out: dict = {"runs": len(per_run)}
    for m in AGG_METRICS:
        vals = [s[m] for s in per_run.values() if s[m] is not None]
        out[m] = (
            {
                "mean": float(np.mean(vals)),
                "std": float(np.std(vals, ddof=1)) if len(vals) > 1 else 0.0,
            }
            if vals
            else None
        )
    return out


# ---------------------------------------------------------------------------------------
# report.json


def episode_row(r: EpisodeResult) -> dict:
    """The schema fields in order, then the extras."""
    d = r.to_dict()
    return {
        **{k: d[k] for k in SCHEMA_FIELDS},
        **{k: v for k, v in d.items() if k not in SCHEMA_FIELDS},
    }


def json_safe(x):
    """JSON has no NaN: non-finite floats become null."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if isinstance(x, np.generic):
        return json_safe(x.item())
    return x


def build_report(
    results: Sequence[EpisodeResult],
    errors: Iterable[str] = (),
    resamples: int = 1000,
    seed: int = 0,
) -> dict:
    return json_safe(
        {
            "episodes": [episode_row(r) for r in results],
            "aggregate": aggregate(results, resamples, seed),
            "errors": list(errors),
        }
    )


def write_json(report: dict, path: Path | str) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(report, indent=2, allow_nan=False) + "\n")


def load_results(report: dict, run: str = "") -> list[EpisodeResult]:
    """Results back from a report dict; ``run`` labels episodes that have none."""
    results = [EpisodeResult.from_dict(e) for e in report.get("episodes", [])]
    for r in results:
        r.run = r.run or run
    return results


def merge_reports(paths: Sequence[Path | str], resamples: int = 1000, seed: int = 0) -> dict:
    """One report over several runs (seeds): episodes pooled, runs labelled by file stem
    where the episodes carry no run label; "runs" / "across_runs" aggregate per run."""
    results: list[EpisodeResult] = []
    errors: list[str] = []
    for p in paths:
        report = json.loads(Path(p).read_text())
        results += load_results(report, run=Path(p).stem if len(paths) > 1 else "")
        errors += report.get("errors", [])
    return build_report(results, errors, resamples, seed)


# ---------------------------------------------------------------------------------------
# CSV and Markdown


def write_csv(results: Sequence[EpisodeResult], path: Path | str) -> None:
    rows = [episode_row(r) for r in results]
    fields = list(rows[0]) if rows else list(SCHEMA_FIELDS)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: "" if v is None else v for k, v in row.items()})


def _fmt(metric: str, value: float | None) -> str:
    if value is None:
        return "--"
    if metric in ("sr", "tcr"):
        return f"{100 * value:.0f}%"
    return f"{value:.1f}"


def _fmt_ci(metric: str, s: dict) -> str:
    ci = s["ci"].get(metric)
    if s[metric] is None:
        return "--"
    if not ci:
        return _fmt(metric, s[metric])
    if metric in ("sr", "tcr"):
        return f"{100 * s[metric]:.0f}% [{100 * ci[0]:.0f}, {100 * ci[1]:.0f}]"
    return f"{s[metric]:.1f} [{ci[0]:.1f}, {ci[1]:.1f}]"


SPLIT_LABELS = {"seen-test": "Seen", "unseen-test": "Unseen"}
COLUMN_LABELS = {"sr": "SR↑", "tcr": "TCR↑", "atf": "ATF↑", "ade": "ADE↓", "derr": "dErr↓"}


def markdown_tables(report: dict) -> str:
    """The paper's closed-loop table (rows = policies; SR TCR ATF ADE dErr, each per split),
    then a per-grade breakdown with 95% bootstrap CIs."""
    policies = report["aggregate"]["policies"]
    splits = sorted({s for p in policies.values() for s in p["splits"]}, key=_split_key)
    labels = [SPLIT_LABELS.get(s, s) for s in splits]
    lines = [
        "| Method | "
        + " | ".join(f"{COLUMN_LABELS[m]} {lab}" for m in CI_METRICS for lab in labels)
        + " |"
    ]
    lines.append("| --- |" + " --- |" * (len(CI_METRICS) * len(splits)))
    for name, p in policies.items():
        cells = []
        for m in CI_METRICS:
            for s in splits:
                st = p["splits"].get(s, {}).get("all")
                cells.append(_fmt(m, st[m]) if st else "--")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    out = [
        "Closed-loop comparison (SR, TCR, ATF higher is better; ADE, dErr lower; ATF in decision "
        "steps, ADE and dErr in m; means over valid episodes).",
        "",
        *lines,
        "",
        "Per grade, with 95% bootstrap confidence intervals over episodes (n = valid / all).",
        "",
        "| Method | Split | Grade | n | " + " | ".join(COLUMN_LABELS[m] for m in CI_METRICS) + " |",
        "| --- | --- | --- | --- |" + " --- |" * len(CI_METRICS),
    ]
    for name, p in policies.items():
        for s in splits:
            for grade, st in p["splits"].get(s, {}).items():
                if st["episodes"] == 0:
                    continue
                cells = " | ".join(_fmt_ci(m, st) for m in CI_METRICS)
                out.append(
                    f"| {name} | {SPLIT_LABELS.get(s, s)} | {grade} | {st['valid']}/{st['episodes']} | {cells} |"
                )
    if "across_runs" in report["aggregate"]:
        ar = report["aggregate"]["across_runs"]
        out += ["", f"Across {ar['runs']} runs (mean ± std of per-run means):", ""]
        out.append("| " + " | ".join(COLUMN_LABELS[m] for m in CI_METRICS) + " |")
        out.append("|" + " --- |" * len(CI_METRICS))
        cells = []
        for m in CI_METRICS:
            v = ar[m]
            if v is None:
                cells.append("--")
            elif m in ("sr", "tcr"):
                cells.append(f"{100 * v['mean']:.0f}% ± {100 * v['std']:.0f}")
            else:
                cells.append(f"{v['mean']:.1f} ± {v['std']:.1f}")
        out.append("| " + " | ".join(cells) + " |")
    invalid = [e for e in report["episodes"] if not e["valid"]]
    if invalid:
        out += ["", f"Invalid episodes ({len(invalid)}):", ""]
        out += [f"- {e['episode_id']}: {e['reason']}" for e in invalid]
    return "\n".join(out) + "\n"
