"""Open-loop evaluation over held-out windows (paper section 5.1 and its open-loop tables).

Any policy behind ``cosfly_policy.interface.Policy`` answers each window; its Prediction is
scored against the truth: ADE / First DE / Final DE over the 8 implied waypoints (m), box
IoU and centre error (px on 640x360) where the target is in view, Vis F1 (visible =
positive, threshold 0.5). Windows are graded by invisible frames in the 4-frame history
(Easy 0, Medium 1-2, Hard 3-4) and sampled to a target grade mix (the paper's rebalanced
sets: 50/30/20 Easy/Medium/Hard on seen-test), seeded.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
from cosfly_policy.interface import Policy, Prediction, Window
from cosfly_sim.limits import ACTION_HORIZON, FRAMES_PER_STEP, HISTORY_FRAMES, wrap_angle
from tqdm import tqdm

from cosfly_eval.metrics import (
    GRADES,
    box_iou,
    centre_error_px,
    displacement_errors,
    grade_window,
    vis_f1,
)

log = logging.getLogger("cosfly_eval.openloop")

PAPER_MIX = {"Easy": 0.5, "Medium": 0.3, "Hard": 0.2}


@dataclass
class OpenLoopSample:
    """One held-out window and its truth.

    chunk:   (H_a, 4) the true deltas of the next 8 decision steps (m, rad).
    box:     (4,) the true current box, 0-1000 grid (zeros if not in view).
    visible: the current frame's visibility flag.
    """

    window: Window
    chunk: np.ndarray
    box: np.ndarray
    visible: bool
    split: str = ""
    episode_id: str = ""

    @property
    def grade(self) -> str:
        return grade_window(self.window.visible)


def windows_from_rollout(
    frames: np.ndarray,
    poses: np.ndarray,
    boxes: np.ndarray,
    visible: np.ndarray,
    prompt: str,
    split: str = "",
    episode_id: str = "",
) -> list[OpenLoopSample]:
    """Windows of one recorded rollout (e.g. the expert's), one per decision step that has
    8 executed steps after it.

    frames (T, 360, 640, 3) uint8; poses (T, 4) UAV x y z yaw; boxes (T, 4); visible (T,).
    Decision k sees frames 5k..5k+4; its true chunk is the UAV's displacement between the
    end frames of steps k..k+8 (frame 5j+4 for step j).
    """
    poses = np.asarray(poses, dtype=np.float64)
    t = poses.shape[0]
    out = []
    k = 0
    while FRAMES_PER_STEP * (k + ACTION_HORIZON) + FRAMES_PER_STEP - 1 < t:
        first = FRAMES_PER_STEP * k
        idx = np.arange(first, first + HISTORY_FRAMES)
        ends = FRAMES_PER_STEP * np.arange(k, k + ACTION_HORIZON + 1) + FRAMES_PER_STEP - 1
        chunk = np.diff(poses[ends], axis=0)
        chunk[:, 3] = [wrap_angle(a) for a in chunk[:, 3]]
        window = Window(
            frames=np.asarray(frames[idx]),
            prompt=prompt,
            poses=poses[idx],
            boxes=np.asarray(boxes[idx[:-1]], dtype=np.float32),
            visible=np.asarray(visible[idx[:-1]], dtype=bool),
            step=k,
            stamp=0.0,
        )
        out.append(
            OpenLoopSample(
                window,
                chunk,
                np.asarray(boxes[idx[-1]], np.float64),
                bool(visible[idx[-1]]),
                split,
                episode_id,
            )
        )
        k += 1
    return out


def expert_rollout_samples(env, spec, split: str = "") -> list[OpenLoopSample]:
    """Fly one episode with the privileged expert in a ``cosfly_sim`` TrackingEnv (rendering
    on) and cut its recording into windows (``windows_from_rollout``). A collision ends the
    recording early; the windows before it are kept."""
    records = list(env.reset(spec))
    while not env.done:
        records += env.step(env.expert_chunk()[0]).frames
    return windows_from_rollout(
        frames=np.stack([r.image for r in records]),
        poses=np.stack([r.uav_pose for r in records]),
        boxes=np.stack([r.truth.bbox for r in records]),
        visible=np.array([r.truth.visible for r in records]),
        prompt=spec.prompt,
        split=split or spec.suite,
        episode_id=spec.episode_id,
    )


def rebalance(
    grades: Sequence[str], total: int, mix: dict[str, float] = PAPER_MIX, seed: int = 0
) -> np.ndarray:
    """Indices of a grade-rebalanced subset: round(total * mix[g]) windows of each grade g,
    drawn without replacement (seeded); a grade with fewer windows keeps all of them (the
    paper's unseen-test Medium / Hard slices). Sorted, so the subset keeps pool order."""
    grades = np.asarray(grades)
    rng = np.random.default_rng(seed)
    chosen = []
    for g in GRADES:
        pool = np.flatnonzero(grades == g)
        want = round(total * mix.get(g, 0.0))
        if pool.size <= want:
            if pool.size < want:
                log.info(
                    "grade %s: %d windows available, %d wanted; keeping all", g, pool.size, want
                )
            chosen.append(pool)
        else:
            chosen.append(rng.choice(pool, size=want, replace=False))
    return np.sort(np.concatenate(chosen)) if chosen else np.zeros(0, int)


@dataclass
class OpenLoopScores:
    """Per-sample scores (N = number of samples)."""

    grades: np.ndarray  # (N,) str
    de: np.ndarray  # (N, 3) ADE, First DE, Final DE
    iou: np.ndarray  # (N,), nan where the true box is empty
    centre_px: np.ndarray  # (N,), nan where the true box is empty
    vis_prob: np.ndarray  # (N,)
    vis_true: np.ndarray  # (N,) bool
    holds: int = 0  # predictions replaced by a hold (exception / non-finite)
    splits: np.ndarray = field(default_factory=lambda: np.zeros(0, str))


def score(predictions: Sequence[Prediction], samples: Sequence[OpenLoopSample]) -> OpenLoopScores:
    """Score predictions against their samples' truth."""
    if len(predictions) != len(samples):
        raise ValueError(f"{len(predictions)} predictions for {len(samples)} samples")
    pred_chunk = np.stack(
        [np.asarray(p.chunk, np.float64).reshape(ACTION_HORIZON, 4) for p in predictions]
    )
    true_chunk = np.stack([np.asarray(s.chunk, np.float64) for s in samples])
    pred_box = np.stack([np.asarray(p.box, np.float64) for p in predictions])
    true_box = np.stack([np.asarray(s.box, np.float64) for s in samples])
    has_box = (true_box[:, 2] > true_box[:, 0]) & (true_box[:, 3] > true_box[:, 1])
    return OpenLoopScores(
        grades=np.array([s.grade for s in samples]),
        de=displacement_errors(pred_chunk, true_chunk),
        iou=np.where(has_box, box_iou(pred_box, true_box), np.nan),
        centre_px=np.where(has_box, centre_error_px(pred_box, true_box), np.nan),
        vis_prob=np.array([float(p.visibility) for p in predictions]),
        vis_true=np.array([s.visible for s in samples], dtype=bool),
        splits=np.array([s.split for s in samples]),
    )


def _nanmean(x: np.ndarray) -> float | None:
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else None


def summarize(scores: OpenLoopScores, mask: np.ndarray | None = None) -> dict:
    """Overall metrics and ADE per grade (the paper's open-loop columns)."""
    m = np.ones(scores.grades.size, bool) if mask is None else mask
    f1 = vis_f1(scores.vis_prob[m], scores.vis_true[m]) if m.any() else math.nan
    out = {
        "windows": int(m.sum()),
        "ade": _nanmean(scores.de[m, 0]),
        "first_de": _nanmean(scores.de[m, 1]),
        "final_de": _nanmean(scores.de[m, 2]),
        "iou": _nanmean(scores.iou[m]),
        "centre_px": _nanmean(scores.centre_px[m]),
        "boxes_scored": int(np.isfinite(scores.iou[m]).sum()),
        "vis_f1": None if math.isnan(f1) else f1,
        "holds": scores.holds,
        "grades": {},
    }
    for g in GRADES:
        gm = m & (scores.grades == g)
        out["grades"][g] = {"windows": int(gm.sum()), "ade": _nanmean(scores.de[gm, 0])}
    return out


def predict_all(
    policy: Policy, samples: Sequence[OpenLoopSample], progress: bool = True
) -> tuple[list[Prediction], int]:
    """The policy's answer per window; an exception or a non-finite answer becomes a hold
    (as the tracker would fly it) and is counted."""
    policy.reset()
    preds: list[Prediction] = []
    holds = 0
    last_episode = None
    for s in tqdm(
        samples, desc=f"open-loop {policy.name}", unit="win", disable=not progress, leave=False
    ):
        if s.episode_id != last_episode:
            policy.reset()  # windows of a new episode: no state carries over
            last_episode = s.episode_id
        try:
            p = policy.predict(s.window)
            if not p.is_finite():
                raise ValueError("non-finite prediction")
        except Exception as err:
            log.warning(
                "%s: window %s/%d: %s; scored as a hold",
                policy.name,
                s.episode_id,
                s.window.step,
                err,
            )
            p = Prediction.hold(str(err))
            holds += 1
        preds.append(p)
    return preds, holds


def evaluate_policy(
    policy: Policy,
    samples: Sequence[OpenLoopSample],
    total: int | None = None,
    mix: dict[str, float] = PAPER_MIX,
    seed: int = 0,
    progress: bool = True,
) -> dict:
    """Rebalance (if ``total``), predict, score and summarise, per split ("all" too)."""
    if total is not None:
        samples = [samples[i] for i in rebalance([s.grade for s in samples], total, mix, seed)]
    preds, holds = predict_all(policy, samples, progress)
    scores = score(preds, samples)
    scores.holds = holds
    result = {"policy": policy.name, "all": summarize(scores), "splits": {}}
    for split in sorted(set(scores.splits.tolist()) - {""}):
        result["splits"][split] = summarize(scores, scores.splits == split)
    return result


def _f(x: float | None, digits: int) -> str:
    return "--" if x is None else f"{x:.{digits}f}"


def openloop_table(results: Iterable[dict], split: str | None = None) -> str:
    """Markdown in the paper's open-loop layout: Method | ADE Overall Easy Medium Hard |
    First DE | Final DE | IoU | Cen. (px) | Vis F1."""
    lines = [
        "| Method | ADE (m)↓ Overall | Easy | Medium | Hard | First DE (m)↓ | Final DE (m)↓ | IoU↑ | Cen. (px)↓ | Vis F1↑ |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in results:
        s = r["splits"].get(split) if split else r["all"]
        if s is None:
            continue
        g = s["grades"]
        cells = [
            _f(s["ade"], 4), _f(g["Easy"]["ade"], 4), _f(g["Medium"]["ade"], 4), _f(g["Hard"]["ade"], 4),
            _f(s["first_de"], 4), _f(s["final_de"], 4), _f(s["iou"], 3), _f(s["centre_px"], 1), _f(s["vis_f1"], 3),
        ]  # fmt: skip
        lines.append(f"| {r['policy']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
