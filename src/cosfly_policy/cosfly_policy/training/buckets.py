"""Stage-3 curriculum buckets and the weighted sampler (paper eq. bucket, section 4.3).

Each window gets exactly one bucket by the fixed priority rule over its K + H_a span:
long_occ > avoid_tight > avoid_loose > sharp_turn > short_occ > turn > small_alt > cruise.
Stage 3 samples windows with weights 1 : 1.5 : 2 : 3 over cruise / turn / avoid_loose /
avoid_tight (the paper's ratio) and fills a 15% quota with long-occlusion windows.

The thresholds the paper leaves open are ours and live in ``BucketThresholds``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from cosfly_sim.limits import BOX_GRID, FRAMES_PER_STEP, HISTORY_FRAMES, IMAGE_HEIGHT

from .windows import Trajectory, WindowIndex, target_chunk

BUCKETS = (
    "long_occ",
    "avoid_tight",
    "avoid_loose",
    "sharp_turn",
    "short_occ",
    "turn",
    "small_alt",
    "cruise",
)


@dataclass(frozen=True)
class BucketThresholds:
    long_occ_frames: int = 4  # >= 4 invisible frames of the 5 (paper)
    sharp_turn_deg: float = 30.0  # cumulative |yaw| over the chunk (paper)
    turn_deg: float = 10.0
    tight_clearance_m: float = 3.0  # "small obstacle distance while heading changes"
    loose_clearance_m: float = 6.0
    avoid_heading_deg: float = 10.0
    small_box_px: float = 12.0  # box height on the 640x360 image
    alt_change_m: float = 1.0


def assign_bucket(
    traj: Trajectory, window: WindowIndex, thresholds: BucketThresholds = BucketThresholds()
) -> str:
    """The bucket of one window, by the priority rule."""
    t = thresholds
    end = window.end_frame
    span = slice(end - HISTORY_FRAMES + 1, end + FRAMES_PER_STEP * 8 + 1)
    chunk = target_chunk(traj.poses, end)
    yaw_total = math.degrees(abs(float(np.sum(chunk[:, 3]))))
    heading_changes = yaw_total >= t.avoid_heading_deg
    clearance = float(np.min(traj.clearance[span]))
    inputs = traj.visible[end - HISTORY_FRAMES + 1 : end + 1]
    n_invisible = int(np.count_nonzero(~inputs))
    box = traj.boxes[end]
    box_px = (box[3] - box[1]) * IMAGE_HEIGHT / BOX_GRID
    alt_change = float(np.ptp(traj.poses[span, 2]))

    if n_invisible >= t.long_occ_frames:
        return "long_occ"
    if heading_changes and clearance < t.tight_clearance_m:
        return "avoid_tight"
    if heading_changes and clearance < t.loose_clearance_m:
        return "avoid_loose"
    if yaw_total >= t.sharp_turn_deg:
        return "sharp_turn"
    if n_invisible > 0:
        return "short_occ"
    if yaw_total >= t.turn_deg:
        return "turn"
    if (inputs[-1] and box_px < t.small_box_px) or alt_change >= t.alt_change_m:
        return "small_alt"
    return "cruise"


@dataclass(frozen=True)
class CurriculumWeights:
    """Stage-3 sampling weights per bucket. cruise/turn/avoid_loose/avoid_tight follow the
    paper's 1:1.5:2:3; the other buckets' weights are ours."""

    weights: dict[str, float] = field(
        default_factory=lambda: {
            "cruise": 1.0,
            "turn": 1.5,
            "avoid_loose": 2.0,
            "avoid_tight": 3.0,
            "sharp_turn": 2.0,
            "short_occ": 1.5,
            "small_alt": 1.0,
        }
    )
    long_occ_quota: float = 0.15


def curriculum_probabilities(
    buckets: list[str], weights: CurriculumWeights = CurriculumWeights()
) -> np.ndarray:
    """Per-window sampling probabilities: long_occ windows share ``long_occ_quota`` of the
    mass equally; every other window gets mass proportional to its bucket weight. A quota
    with no long_occ window (or no other window) gives the mass to what exists."""
    labels = np.asarray(buckets)
    if labels.size == 0:
        raise ValueError("no windows to sample from: every bucket is empty")
    unknown = sorted(set(labels.tolist()) - set(BUCKETS))
    if unknown:
        raise ValueError(f"unknown bucket(s): {', '.join(unknown)}")
    is_long = labels == "long_occ"
    raw = np.array([0.0 if b == "long_occ" else weights.weights[b] for b in labels])
    probs = np.zeros(len(labels))
    n_long = int(is_long.sum())
    quota = weights.long_occ_quota if n_long and n_long < len(labels) else float(n_long > 0)
    if n_long:
        probs[is_long] = quota / n_long
    if raw.sum() > 0:
        probs[~is_long] = (1.0 - quota) * raw[~is_long] / raw[~is_long].sum()
    return probs / probs.sum()


class CurriculumSampler:
    """Draws window indices with the Stage-3 probabilities, reproducibly from a seed."""

    def __init__(
        self, buckets: list[str], weights: CurriculumWeights = CurriculumWeights(), seed: int = 0
    ):
        self.probabilities = curriculum_probabilities(buckets, weights)
        self.seed = seed
        self.rng = np.random.default_rng(seed)

    def sample(self, n: int) -> np.ndarray:
        return self.rng.choice(len(self.probabilities), size=n, p=self.probabilities)

    def sample_at(self, step: int, n: int) -> np.ndarray:
        """The ``n`` draws of training step ``step``: a pure function of (seed, step), so a
        resumed run and every data-parallel rank draw the same global batch."""
        rng = np.random.default_rng([self.seed, step])
        return rng.choice(len(self.probabilities), size=n, p=self.probabilities)
