"""The paper's five-ray line-of-sight test and the target's truth box.

Rays go from the camera to the target's centre, head, feet, left and right side (this
order). A ray is blocked when scene geometry hits it at least 0.5 m before its target
point; the target's own bodies and the UAV are outside the rays' collision mask, so they
never block. vis_frac = unblocked / 5. A frame is visible when the projected body box
intersects the image, vis_frac >= 0.6 and 2 < distance < 50 (DESIGN.md section 2).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import pybullet as pb

from .limits import BOX_GRID, VIS_FRAC_VISIBLE, VISIBLE_DISTANCE_M
from .world.scene import RAY_MASK

RAY_POINTS = ("centre", "head", "feet", "left", "right")
BLOCK_MARGIN_M = 0.5


@dataclass
class RayHit:
    point: str  # "centre", "head", "feet", "left", "right"
    blocked: bool
    blocker_id: int  # PyBullet body id, -1 if none
    blocker_kind: str  # "building", "tree", ... or ""
    blocker_name: str  # e.g. "building_12"
    hit_distance: float  # m from the camera, nan if none


@dataclass
class FrameTruth:
    frame: int
    stamp: float
    visible: bool
    in_view: bool
    vis_frac: float
    distance: float
    bbox: np.ndarray  # (4,) float32, x1 y1 x2 y2 on the 0-1000 grid; zeros if not in view
    target_pose: np.ndarray  # (4,) x, y, z, yaw of the target (map)
    rays: list[RayHit] = field(default_factory=list)

    @property
    def occluded(self) -> bool:
        """occ_f of the grading protocol (no in-view term, DESIGN.md section 2)."""
        lo, hi = VISIBLE_DISTANCE_M
        return not (self.vis_frac >= VIS_FRAC_VISIBLE and lo < self.distance < hi)


def cast_rays(
    client: int,
    origin: np.ndarray,
    points: dict[str, np.ndarray],
    describe: Callable[[int], tuple[str, str]],
) -> list[RayHit]:
    """Five (or any number of) LOS rays in one rayTestBatch call."""
    names = [n for n in RAY_POINTS if n in points]
    starts = [list(map(float, origin))] * len(names)
    ends = [list(map(float, points[n])) for n in names]
    results = pb.rayTestBatch(starts, ends, collisionFilterMask=RAY_MASK, physicsClientId=client)
    hits = []
    for name, end, (body, _link, fraction, _pos, _normal) in zip(names, ends, results, strict=True):
        length = math.dist(origin, end)
        distance = fraction * length
        blocked = body >= 0 and distance <= length - BLOCK_MARGIN_M
        if blocked:
            kind, label = describe(body)
            hits.append(RayHit(name, True, int(body), kind, label, float(distance)))
        else:
            hits.append(RayHit(name, False, -1, "", "", float("nan")))
    return hits


def project_box(
    uv: np.ndarray, depth: np.ndarray, width: int, height: int, near: float = 0.1
) -> tuple[bool, np.ndarray]:
    """In-view flag and the clipped (4,) 0-1000 box of projected body points (N, 2)."""
    front = depth > near
    if not front.any():
        return False, np.zeros(4, dtype=np.float32)
    pts = uv[front]
    x1, y1 = pts.min(axis=0)
    x2, y2 = pts.max(axis=0)
    x1, x2 = np.clip([x1, x2], 0, width)
    y1, y2 = np.clip([y1, y2], 0, height)
    if x2 - x1 <= 0 or y2 - y1 <= 0:
        return False, np.zeros(4, dtype=np.float32)
    box = np.array([x1 / width, y1 / height, x2 / width, y2 / height]) * BOX_GRID
    return True, box.astype(np.float32)


def frame_truth(
    frame: int,
    stamp: float,
    in_view: bool,
    bbox: np.ndarray,
    rays: list[RayHit],
    distance: float,
    target_pose: np.ndarray,
) -> FrameTruth:
    vis_frac = sum(not r.blocked for r in rays) / len(RAY_POINTS)
    lo, hi = VISIBLE_DISTANCE_M
    visible = bool(in_view and vis_frac >= VIS_FRAC_VISIBLE and lo < distance < hi)
    return FrameTruth(
        frame=frame,
        stamp=stamp,
        visible=visible,
        in_view=bool(in_view),
        vis_frac=float(vis_frac),
        distance=float(distance),
        bbox=bbox if in_view else np.zeros(4, dtype=np.float32),
        target_pose=np.asarray(target_pose, dtype=np.float64),
        rays=rays,
    )
