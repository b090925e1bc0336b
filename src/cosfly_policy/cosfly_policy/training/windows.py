"""Training windows from expert trajectories (paper section 4.3, "Long-occlusion mining").

A trajectory is one expert rollout at frame resolution. A window ends at frame ``f``: its
inputs are frames f-K+1..f (K=5) and its target chunk is the expert's displacement over
the next H_a=8 decision steps, ``pose[f+5j] - pose[f+5(j-1)]`` for j = 1..8, so windows
can start at every frame, not only at decision boundaries.

Two builders share one filter:
- the default builder: at most ``max_invisible=2`` invisible history frames (the K-1
  frames before the current one), at least one visible history frame;
- the relaxed long-occlusion miner: ``max_invisible=4``, ``min_visible_history=0`` and
  ``max_alt_jump=3.0`` m (a window whose altitude moves more than that is dropped, since a
  target lost through a big climb is not a recovery case).

``max_invisible`` counts history frames, so the miner admits windows with 4 of 5 and 5 of 5
invisible inputs (the current frame may be invisible too), as the paper's counts show.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from cosfly_sim.limits import ACTION_HORIZON, FRAMES_PER_STEP, HISTORY_FRAMES, wrap_angle


@dataclass
class Trajectory:
    """One expert rollout, per frame (F frames).

    poses:     (F, 4) UAV x, y, z, yaw (map, m and rad).
    visible:   (F,) bool, the contract's visible flag.
    boxes:     (F, 4) truth boxes on the 0-1000 grid (zeros when not in view).
    clearance: (F,) metres from the UAV to the nearest obstacle (inf if unknown).
    """

    trajectory_id: str
    poses: np.ndarray
    visible: np.ndarray
    boxes: np.ndarray
    clearance: np.ndarray
    collided: bool = False
    n_bad: int = 0

    def __len__(self) -> int:
        return len(self.poses)


@dataclass(frozen=True)
class WindowRule:
    max_invisible: int = 2
    min_visible_history: int = 1
    max_alt_jump: float | None = None


DEFAULT_RULE = WindowRule()
LONG_OCCLUSION_RULE = WindowRule(max_invisible=4, min_visible_history=0, max_alt_jump=3.0)


@dataclass
class WindowIndex:
    """A window of a trajectory: the frame it ends at and why it was admitted."""

    trajectory_id: str
    end_frame: int
    n_invisible: int  # invisible frames among the K input frames
    n_invisible_history: int  # among the K-1 history frames (the open-loop grade)


def keep_trajectory(traj: Trajectory, max_bad: int = 5) -> bool:
    """The paper's trajectory filter: drop collisions, keep n_bad < 5."""
    return not traj.collided and traj.n_bad < max_bad


def target_chunk(poses: np.ndarray, end_frame: int) -> np.ndarray:
    """(H_a, 4) expert deltas after ``end_frame``: displacement and wrapped yaw change per
    decision step."""
    idx = end_frame + FRAMES_PER_STEP * np.arange(ACTION_HORIZON + 1)
    path = poses[idx]
    chunk = np.diff(path, axis=0)
    chunk[:, 3] = [wrap_angle(a) for a in chunk[:, 3]]
    return chunk.astype(np.float32)


def build_windows(traj: Trajectory, rule: WindowRule = DEFAULT_RULE) -> list[WindowIndex]:
    """Every admissible window of a trajectory under ``rule``."""
    k, horizon = HISTORY_FRAMES, FRAMES_PER_STEP * ACTION_HORIZON
    windows = []
    for end in range(k - 1, len(traj) - horizon):
        inputs = traj.visible[end - k + 1 : end + 1]
        visible_history = int(np.count_nonzero(inputs[:-1]))
        invisible_history = k - 1 - visible_history
        if invisible_history > rule.max_invisible or visible_history < rule.min_visible_history:
            continue
        if rule.max_alt_jump is not None:
            z = traj.poses[end - k + 1 : end + horizon + 1, 2]
            if z.max() - z.min() > rule.max_alt_jump:
                continue
        n_invisible = int(np.count_nonzero(~inputs))
        windows.append(WindowIndex(traj.trajectory_id, end, n_invisible, invisible_history))
    return windows


def mine_long_occlusion(traj: Trajectory) -> list[WindowIndex]:
    """The relaxed miner's extra windows: those the default builder rejects."""
    default = {w.end_frame for w in build_windows(traj, DEFAULT_RULE)}
    return [w for w in build_windows(traj, LONG_OCCLUSION_RULE) if w.end_frame not in default]
