"""The paper's metrics on plain numpy series: no ROS, no bags.

Closed loop (DESIGN.md section 2, "Our reading of the closed-loop metrics", binding):
frames are the 0.5 s camera frames 0..F-1 (F = planned_frames); an episode executes frames
0..n-1 (n <= F). Frames 0..4 are the pre-roll; decision step k (1-based) ends at frame
5k+4. Frames that were never executed count as not visible.

Open loop (paper section 5.1, "Metrics"): displacement errors over the 8 waypoints implied
by a chunk of deltas, box IoU, centre error in pixels, visibility F1.

Everything here is a pure function of arrays so the bag evaluator, the live evaluator node
and the open-loop evaluator share one implementation.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from cosfly_sim.limits import (
    BOX_GRID,
    FRAME_DT,
    FRAMES_PER_STEP,
    IMAGE_HEIGHT,
    IMAGE_WIDTH,
    STANDOFF_M,
    VIS_FRAC_VISIBLE,
    VISIBLE_DISTANCE_M,
)

SR_VISIBLE_RATE = 0.8  # SR needs at least this fraction of the F planned frames visible
SR_FINAL_FRAMES = 5  # ... and the last 5 planned frames visible
GRADE_BOUNDS = (0.05, 0.20, 0.70)  # Easy < 5% <= Medium < 20% <= Hard <= 70% < dropped
GRADES = ("Easy", "Medium", "Hard")


# ---------------------------------------------------------------------------------------
# Closed loop: building blocks, one per definition


def longest_run(mask: np.ndarray) -> int:
    """Length of the longest run of True in a 1-D boolean array."""
    mask = np.asarray(mask, dtype=bool)
    if mask.size == 0 or not mask.any():
        return 0
    # Run lengths from the positions where the mask switches value.
    padded = np.concatenate(([False], mask, [False]))
    edges = np.flatnonzero(padded[1:] != padded[:-1])
    return int((edges[1::2] - edges[::2]).max())


def planned_visibility(visible: np.ndarray, planned_frames: int) -> np.ndarray:
    """(F,) bool: visible_f over the planned frames; unexecuted frames are not visible."""
    visible = np.asarray(visible, dtype=bool)[:planned_frames]
    out = np.zeros(planned_frames, dtype=bool)
    out[: visible.size] = visible
    return out


def success(visible: np.ndarray, planned_frames: int, collision: bool) -> bool:
    """SR for one episode: >= 80% of the F planned frames visible, no collision, and the
    last 5 planned frames visible (so an episode that ends early fails)."""
    if planned_frames <= 0 or collision:
        return False
    vis = planned_visibility(visible, planned_frames)
    # Integer form of mean >= 0.8, so a rate of exactly 0.8 is not lost to rounding.
    enough = 5 * int(vis.sum()) >= 4 * planned_frames
    final_visible = bool(vis[-SR_FINAL_FRAMES:].all())
    return bool(enough and final_visible)


def track_continuity(visible: np.ndarray, planned_frames: int) -> float:
    """TCR: longest run of consecutive visible frames / F."""
    if planned_frames <= 0:
        return 0.0
    return longest_run(planned_visibility(visible, planned_frames)) / planned_frames


def step_end_frame(step: int) -> int:
    """The frame that ends decision step ``step`` (1-based): 5k+4."""
    return FRAMES_PER_STEP * step + FRAMES_PER_STEP - 1


def steps_touched(frames: int) -> int:
    """Decision steps that produced at least one of ``frames`` executed frames."""
    return max(0, math.ceil((frames - FRAMES_PER_STEP) / FRAMES_PER_STEP))


def step_visibility(visible: np.ndarray, steps: int) -> np.ndarray:
    """(steps,) bool: step k (1-based) is visible when the frame that ends it is visible;
    a step whose end frame was never executed is invisible."""
    visible = np.asarray(visible, dtype=bool)
    out = np.zeros(max(steps, 0), dtype=bool)
    for k in range(1, steps + 1):
        f = step_end_frame(k)
        out[k - 1] = f < visible.size and bool(visible[f])
    return out


def average_tracking_steps(step_visible: np.ndarray, collision_step: int | None = None) -> int:
    """ATF for one episode: the number of decision steps before the first fatal failure.

    step_visible:   (S,) bool over the executed steps 1..S.
    collision_step: the 1-based step during which the UAV collided, or None.
    The first fatal failure is the collision step or the second of two consecutive
    invisible steps, whichever comes first; with none, ATF = S.
    """
    inv = ~np.asarray(step_visible, dtype=bool)
    steps = inv.size
    fatal = steps + 1
    for k in range(2, steps + 1):
        if inv[k - 1] and inv[k - 2]:
            fatal = k
            break
    if collision_step is not None:
        fatal = min(fatal, max(collision_step, 1))
    return int(min(fatal - 1, steps))


def rollout_ade(uav_xyz: np.ndarray, expert_xyz: np.ndarray) -> float:
    """Closed-loop ADE: mean over executed frames of |UAV position - expert position| of the
    same frame index. uav_xyz (n, 3); expert_xyz (>= n, 3)."""
    uav_xyz = np.asarray(uav_xyz, dtype=np.float64)
    expert_xyz = np.asarray(expert_xyz, dtype=np.float64)
    n = uav_xyz.shape[0]
    if n == 0:
        return 0.0
    if expert_xyz.shape[0] < n:
        raise ValueError(f"expert path has {expert_xyz.shape[0]} poses, need {n}")
    return float(np.linalg.norm(uav_xyz - expert_xyz[:n, :3], axis=1).mean())


def standoff_error(distance: np.ndarray, standoff: float = STANDOFF_M) -> float:
    """dErr: mean over executed frames of |d_f - 28|."""
    distance = np.asarray(distance, dtype=np.float64)
    if distance.size == 0:
        return 0.0
    return float(np.abs(distance - standoff).mean())


def occluded(vis_frac: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """occ_f = not (vis_frac_f >= 0.6 and 2 < d_f < 50). Out of view is not occluded."""
    vis_frac = np.asarray(vis_frac, dtype=np.float64)
    distance = np.asarray(distance, dtype=np.float64)
    lo, hi = VISIBLE_DISTANCE_M
    # Tiny tolerance: vis_frac is k/5 stored as float32, so 3/5 must count as >= 0.6.
    return ~((vis_frac >= VIS_FRAC_VISIBLE - 1e-6) & (distance > lo) & (distance < hi))


def occlusion_rate(vis_frac: np.ndarray, distance: np.ndarray) -> float:
    """Mean of occ_f over the given frames (0 for no frames)."""
    occ = occluded(vis_frac, distance)
    return float(occ.mean()) if occ.size else 0.0


def occlusion_streak_s(vis_frac: np.ndarray, distance: np.ndarray) -> float:
    """Longest run of occluded frames, in seconds (frames x 0.5 s)."""
    return longest_run(occluded(vis_frac, distance)) * FRAME_DT


def grade_episode(occ_rate: float) -> str | None:
    """Easy < 5%, Medium 5-20%, Hard 20-70%; None for the dropped > 70% episodes."""
    easy, medium, drop = GRADE_BOUNDS
    if occ_rate < easy:
        return "Easy"
    if occ_rate < medium:
        return "Medium"
    if occ_rate <= drop:
        return "Hard"
    return None


# ---------------------------------------------------------------------------------------
# Closed loop: one episode


@dataclass
class EpisodeSeries:
    """What one episode's metrics need, per executed frame 0..n-1.

    visible:   (n,) bool, TargetTruth.visible.
    vis_frac:  (n,) float, TargetTruth.vis_frac.
    distance:  (n,) float, TargetTruth.distance (m).
    uav_xyz:   (n, 3) UAV position of the same frame (map, m).
    expert_xyz:(F, 3) expert path position per planned frame (map, m).
    planned_frames: F.
    steps:     decision steps executed (EpisodeStatus.step at the end).
    collision: the episode ended in a collision.
    """

    visible: np.ndarray
    vis_frac: np.ndarray
    distance: np.ndarray
    uav_xyz: np.ndarray
    expert_xyz: np.ndarray
    planned_frames: int
    steps: int
    collision: bool = False

    @property
    def frames(self) -> int:
        return int(np.asarray(self.visible).size)


@dataclass
class EpisodeMetrics:
    sr: bool
    tcr: float
    atf: int
    ade: float
    derr: float
    occ_rate: float
    occ_streak_s: float
    collision: bool
    frames: int
    steps: int

    def to_dict(self) -> dict:
        return asdict(self)


def collision_step(series: EpisodeSeries) -> int | None:
    """1-based step of the collision: the last executed step. The reported step count and
    the frames cover the same step unless the colliding step produced no frame, so take the
    larger of the two."""
    if not series.collision:
        return None
    return max(series.steps, steps_touched(series.frames), 1)


def evaluate_series(series: EpisodeSeries) -> EpisodeMetrics:
    """All closed-loop metrics of one episode, as DESIGN.md section 2 defines them."""
    n, big_f = series.frames, series.planned_frames
    for name in ("vis_frac", "distance"):
        if np.asarray(getattr(series, name)).shape[0] != n:
            raise ValueError(
                f"{name} has {np.asarray(getattr(series, name)).shape[0]} frames, visible has {n}"
            )
    if np.asarray(series.uav_xyz).shape[0] != n:
        raise ValueError(
            f"uav_xyz has {np.asarray(series.uav_xyz).shape[0]} frames, visible has {n}"
        )
    steps = max(series.steps, steps_touched(n)) if series.collision else series.steps
    step_vis = step_visibility(series.visible, steps)
    return EpisodeMetrics(
        sr=success(series.visible, big_f, series.collision),
        tcr=track_continuity(series.visible, big_f),
        atf=average_tracking_steps(step_vis, collision_step(series)),
        ade=rollout_ade(series.uav_xyz, series.expert_xyz),
        derr=standoff_error(series.distance),
        occ_rate=occlusion_rate(series.vis_frac, series.distance),
        occ_streak_s=occlusion_streak_s(series.vis_frac, series.distance),
        collision=bool(series.collision),
        frames=n,
        steps=int(steps),
    )


# ---------------------------------------------------------------------------------------
# Open loop


def implied_waypoints(chunk: np.ndarray) -> np.ndarray:
    """(..., H, 4) deltas -> (..., H, 3) positions relative to the current pose (cumsum)."""
    return np.cumsum(np.asarray(chunk, dtype=np.float64)[..., :3], axis=-2)


def displacement_errors(pred_chunk: np.ndarray, true_chunk: np.ndarray) -> np.ndarray:
    """(..., H, 4) predicted and true chunks -> (..., 3): ADE, First DE, Final DE (m)."""
    dist = np.linalg.norm(implied_waypoints(pred_chunk) - implied_waypoints(true_chunk), axis=-1)
    return np.stack([dist.mean(axis=-1), dist[..., 0], dist[..., -1]], axis=-1)


def box_iou(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(..., 4) x1 y1 x2 y2 boxes -> (...,) IoU. The grid scaling does not change IoU."""
    pred = np.asarray(pred, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    ix = np.clip(
        np.minimum(pred[..., 2], truth[..., 2]) - np.maximum(pred[..., 0], truth[..., 0]), 0, None
    )
    iy = np.clip(
        np.minimum(pred[..., 3], truth[..., 3]) - np.maximum(pred[..., 1], truth[..., 1]), 0, None
    )
    inter = ix * iy

    def area(b: np.ndarray) -> np.ndarray:
        return np.clip(b[..., 2] - b[..., 0], 0, None) * np.clip(b[..., 3] - b[..., 1], 0, None)

    union = area(pred) + area(truth) - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def box_centre_px(box: np.ndarray) -> np.ndarray:
    """(..., 4) 0-1000 grid box -> (..., 2) centre in pixels of the 640x360 image."""
    box = np.asarray(box, dtype=np.float64)
    scale = np.array([IMAGE_WIDTH, IMAGE_HEIGHT]) / BOX_GRID
    return 0.5 * (box[..., :2] + box[..., 2:4]) * scale


def centre_error_px(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(..., 4) 0-1000 boxes -> (...,) Euclidean distance of the centres in pixels."""
    return np.linalg.norm(box_centre_px(pred) - box_centre_px(truth), axis=-1)


def vis_f1(prob: np.ndarray, truth: np.ndarray, threshold: float = 0.5) -> float:
    """F1 with visible as the positive class, prediction = prob >= threshold.
    NaN when there is neither a true nor a predicted positive (F1 undefined)."""
    pred = np.asarray(prob, dtype=np.float64) >= threshold
    truth = np.asarray(truth, dtype=bool)
    tp = int((pred & truth).sum())
    fp = int((pred & ~truth).sum())
    fn = int((~pred & truth).sum())
    denom = 2 * tp + fp + fn
    return float(2 * tp / denom) if denom else float("nan")


def grade_window(history_visible: np.ndarray) -> str:
    """Open-loop window grade by invisible frames in the 4-frame history:
    Easy 0, Medium 1-2, Hard 3-4."""
    n_inv = int((~np.asarray(history_visible, dtype=bool)).sum())
    if n_inv == 0:
        return "Easy"
    if n_inv <= 2:
        return "Medium"
    return "Hard"
