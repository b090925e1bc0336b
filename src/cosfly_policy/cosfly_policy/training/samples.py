"""Trajectory records -> JSONL samples (fields images, messages, task, source, extra).

Three files under ``<root>/samples/``, rebuilt from the records on every run (cheap: no
image is touched), each line one sample:

- ``sft.jsonl``: tracking windows. ``source`` is ``sim-expert`` for the default builder's
  windows (K=5, H_a=8, max_invisible=2; the natural distribution of stage 2) and
  ``sim-expert-miner`` for the relaxed long-occlusion miner's extra windows (routed to
  stage 3 only). ``extra`` carries everything the trainer needs in wire units: the 5 poses,
  the 4 previous boxes and visibility flags, the current box and visibility, the (8, 4)
  target chunk, the Stage-3 bucket.
- ``cot.jsonl``: the same windows for the hard buckets (every window not in ``cruise`` /
  ``small_alt``, plus every ``cot_easy_every``-th easy one), each with a teacher trace
  (teacher.py) in ``extra.think`` and in the assistant message's ``<think>`` block.
- ``cpt.jsonl``: spatial questions (spatial_qa.py) over the same frames; ``extra.answer``.

``images`` are paths relative to ``root``, oldest frame first; the last is the current one.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from cosfly_sim.limits import HISTORY_FRAMES

from cosfly_policy.training import spatial_qa
from cosfly_policy.training.buckets import assign_bucket
from cosfly_policy.training.records import TrajectoryRecord, list_records
from cosfly_policy.training.teacher import write_trace
from cosfly_policy.training.windows import (
    LONG_OCCLUSION_RULE,
    WindowIndex,
    build_windows,
    keep_trajectory,
    mine_long_occlusion,
    target_chunk,
)

SAMPLES_DIR = "samples"
EASY_BUCKETS = ("cruise", "small_alt")


@dataclass
class SampleConfig:
    max_bad: int = 5  # keep trajectories with n_bad < max_bad (paper)
    cot_easy_every: int = 10  # 1 in N easy windows also gets a CoT trace
    cpt_every: int = 1  # a CPT question every N frames


def _r(values, digits: int | None = None) -> list:
    """Plain lists for JSON; ``digits`` None keeps full precision (the state the model
    reads must be what the tracker would get live, not a rounded copy)."""
    values = np.asarray(values, np.float64)
    return (values if digits is None else np.round(values, digits)).tolist()


def _images(record: TrajectoryRecord, end: int) -> list[str]:
    base = f"trajectories/{record.trajectory_id}"
    return [f"{base}/{record.frames[i].image}" for i in range(end - HISTORY_FRAMES + 1, end + 1)]


def _window_fields(record: TrajectoryRecord, w: WindowIndex, poses: np.ndarray, bucket: str):
    end = w.end_frame
    span = slice(end - HISTORY_FRAMES + 1, end + 1)
    frames = record.frames
    chunk = target_chunk(poses, end)
    return {
        "trajectory_id": record.trajectory_id,
        "map_family": record.map_family,
        "end_frame": end,
        "prompt": record.prompt,
        "poses": _r(poses[span]),
        "boxes": _r([f.bbox for f in frames[span][:-1]]),
        "visible": [bool(f.visible) for f in frames[span][:-1]],
        "box": _r(frames[end].bbox),
        "visible_now": bool(frames[end].visible),
        "chunk": _r(chunk),
        "bucket": bucket,
        "n_invisible": w.n_invisible,
        "n_invisible_history": w.n_invisible_history,
        # The tracker's predicted-history protocol feeds back the previous decision's
        # answer (about frame end - 5); a perfect one is the truth there.
        "prev_box": _r(frames[end - 5].bbox if end >= 5 else [0.0] * 4),
        "prev_visible": bool(frames[end - 5].visible) if end >= 5 else False,
    }


def _answer(extra: dict) -> str:
    body = {"box": [round(v) for v in extra["box"]], "visible": extra["visible_now"],
            "chunk": _r(extra["chunk"], 2)}  # fmt: skip
    return "<answer>" + json.dumps(body, separators=(",", ":")) + "</answer>"


def _user(text: str) -> dict:
    return {"role": "user", "content": "<image>" * HISTORY_FRAMES + "\n" + text}


def trajectory_samples(record: TrajectoryRecord, cfg: SampleConfig) -> tuple[dict, dict]:
    """All samples of one kept trajectory: ({file: [sample, ...]}, counts)."""
    traj = record.to_trajectory()
    poses = traj.poses
    default = build_windows(traj)
    mined = mine_long_occlusion(traj)
    counts = Counter(
        candidates=len(build_windows(traj, LONG_OCCLUSION_RULE)),
        default=len(default),
        mined=len(mined),
        mined_4of5=sum(w.n_invisible == 4 for w in mined),
        mined_5of5=sum(w.n_invisible == 5 for w in mined),
    )
    out: dict[str, list[dict]] = {"sft": [], "cot": [], "cpt": []}
    easy_seen = 0
    for source, windows in (("sim-expert", default), ("sim-expert-miner", mined)):
        for w in windows:
            bucket = assign_bucket(traj, w)
            counts[f"bucket:{bucket}"] += 1
            extra = _window_fields(record, w, poses, bucket)
            images = _images(record, w.end_frame)
            out["sft"].append({
                "images": images,
                "messages": [_user(record.prompt), {"role": "assistant", "content": _answer(extra)}],
                "task": "track", "source": source, "extra": extra,
            })  # fmt: skip
            if bucket in EASY_BUCKETS:
                easy_seen += 1
                if easy_seen % cfg.cot_easy_every:
                    continue
            think = write_trace(record.frames, w.end_frame, np.asarray(extra["chunk"]))
            cot_extra = dict(extra, think=think)
            out["cot"].append({
                "images": images,
                "messages": [_user(record.prompt), {"role": "assistant",
                             "content": f"<think>{think}</think>" + _answer(extra)}],
                "task": "track_cot", "source": "sim-teacher", "extra": cot_extra,
            })  # fmt: skip
    target = spatial_qa.target_phrase(record.prompt)
    tasks = spatial_qa.TASKS
    for end in range(HISTORY_FRAMES - 1, len(record.frames), cfg.cpt_every):
        frame = record.frames[end]
        for k in range(len(tasks)):  # rotate; fall through to the next task that applies
            task = tasks[(end + k) % len(tasks)]
            qa = spatial_qa.ask(task, frame, target, record.map_family)
            if qa is not None:
                break
        else:
            continue
        question, answer = qa
        counts[f"cpt:{task}"] += 1
        out["cpt"].append({
            "images": _images(record, end),
            "messages": [_user(question), {"role": "assistant", "content": answer}],
            "task": f"cpt_{task}", "source": "sim-cpt",
            "extra": {"trajectory_id": record.trajectory_id, "end_frame": end,
                      "poses": _r(record.poses()[end - HISTORY_FRAMES + 1 : end + 1]),
                      "boxes": _r([f.bbox for f in record.frames[end - HISTORY_FRAMES + 1 : end]]),
                      "visible": [bool(f.visible) for f in record.frames[end - HISTORY_FRAMES + 1 : end]],
                      "question": question, "answer": answer},
        })  # fmt: skip
    return out, dict(counts)


def build_samples(root: Path, cfg: SampleConfig | None = None) -> dict:
    """Write samples/{sft,cot,cpt}.jsonl from every finished record; returns the counts
    (also the input of stats.py). Unreadable records are counted and named, not fatal."""
    cfg = cfg or SampleConfig()
    root = Path(root)
    out_dir = root / SAMPLES_DIR
    out_dir.mkdir(parents=True, exist_ok=True)
    totals: Counter = Counter()
    families: Counter = Counter()
    problems: list[str] = []
    files = {name: open(out_dir / f"{name}.jsonl.tmp", "w") for name in ("sft", "cot", "cpt")}
    try:
        for directory in list_records(root):
            totals["raw_trajectories"] += 1
            try:
                record = TrajectoryRecord.load(directory)
            except ValueError as exc:
                problems.append(str(exc))
                totals["unreadable_trajectories"] += 1
                continue
            totals["raw_frames"] += len(record.frames)
            if record.collided:
                totals["dropped_collision"] += 1
                continue
            if not keep_trajectory(record.to_trajectory(), cfg.max_bad):
                totals["dropped_n_bad"] += 1
                continue
            if any(not f.image for f in record.frames):
                problems.append(f"{directory}: rendered without images, not usable for training")
                totals["dropped_no_images"] += 1
                continue
            totals["clean_trajectories"] += 1
            totals["clean_frames"] += len(record.frames)
            families[record.map_family] += 1
            samples, counts = trajectory_samples(record, cfg)
            totals.update(counts)
            for name, rows in samples.items():
                totals[f"{name}_samples"] += len(rows)
                for row in rows:
                    files[name].write(json.dumps(row, separators=(",", ":")) + "\n")
    finally:
        for f in files.values():
            f.close()
    for name in files:
        (out_dir / f"{name}.jsonl.tmp").replace(out_dir / f"{name}.jsonl")
    result = dict(totals)
    result["map_families"] = dict(families)
    result["problems"] = problems
    return result
