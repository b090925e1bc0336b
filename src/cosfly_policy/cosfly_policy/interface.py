"""The one interface between policies and everything that runs them.

Every policy (CosFly-VLA, the baselines, the expert) implements ``Policy.predict``; the
tracker node, the open-loop evaluator, the trainer and RL rollouts call nothing else.
Quantities are in wire units (metres, radians, map frame) except boxes, which the contract
already carries on the 0-1000 grid.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
from cosfly_sim.limits import ACTION_HORIZON, HISTORY_FRAMES, IMAGE_HEIGHT, IMAGE_WIDTH


@dataclass
class Window:
    """One decision's observation o_t = (I_{t-K+1:t}, l, s_t^prev).

    frames:   (K, 360, 640, 3) uint8 RGB, oldest first; the last is the current frame. Or a
              model view (K, 360 / s, 640 / s, 3) for a whole number s, rendered at that size
              (``TrackingEnv(view=...)``), which then comes with its ``crop``.
    prompt:   the task / target prompt.
    poses:    (K, 4) UAV x, y, z, yaw at each frame (map, m and rad).
    boxes:    (K-1, 4) target boxes of the previous frames, 0-1000 grid, zeros if unknown.
    visible:  (K-1,) visibility flags of the previous frames.
    step:     decision index in the episode, from 0.
    stamp:    sim time of the newest frame, seconds.
    privileged: simulator state only the expert may read (None for learned policies).
    crop:     (c, c, 3) uint8, the current frame's full-resolution pixels at ``crop_origin``
              (x0, y0), rendered on their own; only with a model view.
    """

    frames: np.ndarray
    prompt: str
    poses: np.ndarray
    boxes: np.ndarray
    visible: np.ndarray
    step: int = 0
    stamp: float = 0.0
    privileged: dict[str, Any] | None = None
    crop: np.ndarray | None = None
    crop_origin: tuple[int, int] | None = None

    @property
    def view_scale(self) -> int:
        """s: camera pixels per frame pixel along each axis (1 for full frames)."""
        return IMAGE_WIDTH // max(1, int(self.frames.shape[2]))

    def validate(self) -> None:
        """Raise ValueError naming the first field that is not a well-formed window."""
        k = HISTORY_FRAMES
        expected = (k, IMAGE_HEIGHT, IMAGE_WIDTH, 3)
        s = self.view_scale
        if (
            self.frames.ndim != 4
            or self.frames.dtype != np.uint8
            or self.frames.shape != (k, IMAGE_HEIGHT // s, IMAGE_WIDTH // s, 3)
            or IMAGE_WIDTH % s
            or IMAGE_HEIGHT % s
        ):
            raise ValueError(
                f"frames: expected uint8 {expected} or a view of it divided by a whole number, "
                f"got {self.frames.dtype} {self.frames.shape}"
            )
        if s > 1 and (
            self.crop is None
            or self.crop_origin is None
            or self.crop.dtype != np.uint8
            or self.crop.ndim != 3
            or self.crop.shape[2] != 3
        ):
            raise ValueError("crop: a model view needs its full-resolution uint8 (c, c, 3) crop")
        if self.poses.shape != (k, 4) or not np.all(np.isfinite(self.poses)):
            raise ValueError(f"poses: expected finite ({k}, 4), got {self.poses.shape}")
        if self.boxes.shape != (k - 1, 4) or not np.all(np.isfinite(self.boxes)):
            raise ValueError(f"boxes: expected finite ({k - 1}, 4), got {self.boxes.shape}")
        if self.visible.shape != (k - 1,):
            raise ValueError(f"visible: expected ({k - 1},), got {self.visible.shape}")
        if not self.prompt.strip():
            raise ValueError("prompt: empty")


@dataclass
class Prediction:
    """One decision's answer y_t = (b_t, Delta_{t+1:t+H_a}, v_t).

    box:        (4,) current target box x1 y1 x2 y2, 0-1000 grid.
    visibility: probability that the target is visible in the current frame.
    chunk:      (H_a, 4) waypoint deltas dx dy dz dyaw per decision step (map, m and rad).
    extra:      policy-specific diagnostics (e.g. a generated think block).
    """

    box: np.ndarray
    visibility: float
    chunk: np.ndarray
    extra: dict[str, Any] = field(default_factory=dict)

    @staticmethod
    def hold(reason: str = "") -> Prediction:
        """The safe answer for a decision that cannot be made: stay put, target not seen."""
        return Prediction(
            box=np.zeros(4, np.float32),
            visibility=0.0,
            chunk=np.zeros((ACTION_HORIZON, 4), np.float32),
            extra={"hold": reason or "hold"},
        )

    def is_finite(self) -> bool:
        return bool(
            np.all(np.isfinite(self.box))
            and np.isfinite(self.visibility)
            and np.all(np.isfinite(self.chunk))
        )


@runtime_checkable
class Policy(Protocol):
    """What every policy provides. ``name`` is the id written to TrackerOutput.policy."""

    name: str

    def reset(self) -> None:
        """Forget per-episode state (called at every new episode)."""

    def predict(self, window: Window) -> Prediction:
        """Answer one decision. May raise; callers turn exceptions into a hold."""
