"""The privileged CoT teacher: a reasoning trace written from simulator truth.

The paper's traces come from a 397B teacher model; ours come from the simulator, which
knows everything a good trace should say (DESIGN.md section 5). For a window ending at
frame ``end`` the trace states, in this order:

1. the last visible state: how many frames ago the target was last seen, at what distance
   and where in the image;
2. the occluder: the object the line-of-sight rays of the current frame (or, if they are
   clear, of the latest blocked history frame) hit, named as the ray test reported it
   (``blocker_name``, e.g. ``building_12``), its kind and how many rays it blocks;
3. the relative motion: the target's walking speed and heading over the window, and where
   that puts it relative to the UAV (ahead / behind, left / right);
4. where the target should be now: the last visible target position extrapolated at that
   velocity, as distance and bearing from the current UAV pose;
5. the recovery plan: the expert's next-step motion (forward / sideways / climb / turn) in
   the UAV's own frame, and the reason (keep the 28 m stand-off, recover line of sight).

Words come from TinyVL's vocabulary where possible so traces stay short in tokens.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
from cosfly_sim.limits import FRAME_DT, HISTORY_FRAMES, STANDOFF_M

from cosfly_policy.training.records import FrameInfo

COMPASS = ("east", "north", "west", "south")


def compass(heading_rad: float) -> str:
    """Map-frame heading (ENU, CCW from +x) -> the nearest of east / north / west / south."""
    return COMPASS[int(round(heading_rad / (math.pi / 2))) % 4]


def body_frame(dx: float, dy: float, yaw: float) -> tuple[float, float]:
    """Map-frame displacement -> (forward, left) in the UAV frame of heading ``yaw``."""
    c, s = math.cos(yaw), math.sin(yaw)
    return c * dx + s * dy, -s * dx + c * dy


def bearing_words(forward: float, left: float) -> str:
    """'ahead', 'ahead and to the left', 'behind and to the right', ..."""
    angle = math.degrees(math.atan2(left, forward))
    if abs(angle) <= 15:
        return "ahead"
    side = "left" if angle > 0 else "right"
    if abs(angle) >= 165:
        return "behind"
    if 75 <= abs(angle) <= 105:
        return f"to the {side}"
    front = "ahead" if abs(angle) < 90 else "behind"
    return f"{front} and to the {side}"


def image_side(bbox: list[float]) -> str:
    centre = (bbox[0] + bbox[2]) / 2 / 1000.0
    if centre < 0.4:
        return "left of the image"
    if centre > 0.6:
        return "right of the image"
    return "centre of the image"


def occluder(frame: FrameInfo) -> tuple[str, str, int, float] | None:
    """The object blocking most of the frame's rays: (name, kind, rays blocked, distance m),
    or None if no ray is blocked. Ties go to the nearest hit."""
    blocked = [r for r in frame.rays if r["blocked"] and r["blocker_name"]]
    if not blocked:
        return None
    counts = Counter(r["blocker_name"] for r in blocked)
    best = max(counts.values())
    candidates = [r for r in blocked if counts[r["blocker_name"]] == best]
    hit = min(candidates, key=lambda r: r["hit_distance"] if r["hit_distance"] is not None else 1e9)
    dist = hit["hit_distance"] if hit["hit_distance"] is not None else math.nan
    return hit["blocker_name"], hit["blocker_kind"], best, float(dist)


def target_velocity(frames: list[FrameInfo], end: int) -> np.ndarray:
    """(2,) map-frame target velocity (m/s) over the K frames ending at ``end``."""
    first = max(0, end - HISTORY_FRAMES + 1)
    a, b = np.asarray(frames[first].target_pose[:2]), np.asarray(frames[end].target_pose[:2])
    dt = (end - first) * FRAME_DT
    return (b - a) / dt if dt > 0 else np.zeros(2)


def write_trace(frames: list[FrameInfo], end: int, chunk: np.ndarray) -> str:
    """The reasoning trace for the window ending at frame ``end``.

    frames: the trajectory's frames (truth, rays); chunk: (H_a, 4) the expert's deltas after
    ``end`` (map m / rad), the answer the trace leads to."""
    now = frames[end]
    uav = np.asarray(now.uav_pose)
    parts = []

    last = next((i for i in range(end, -1, -1) if frames[i].visible), None)
    if last == end:
        parts.append(f"the target is visible now at {now.distance:.0f} m, {image_side(now.bbox)}.")
    elif last is None:
        parts.append("the target has not been visible yet.")
    else:
        seen = frames[last]
        parts.append(
            f"last seen {end - last} frames before, at {seen.distance:.0f} m, "
            f"{image_side(seen.bbox)}."
        )

    blocker = occluder(now)
    if blocker is None and not now.visible:
        blocker = next(
            (occluder(frames[i]) for i in range(end - 1, max(-1, end - HISTORY_FRAMES), -1)
             if occluder(frames[i]) is not None),
            None,
        )  # fmt: skip
    if blocker is not None:
        name, kind, n, dist = blocker
        where = f", {dist:.0f} m from the camera" if math.isfinite(dist) else ""
        parts.append(f"{n} of 5 rays are blocked by {name}, a {kind.replace('_', ' ')}{where}.")
    elif not now.in_view:
        parts.append("the line of sight is clear but the target is outside the view.")
    else:
        parts.append("the line of sight is clear.")

    vel = target_velocity(frames, end)
    speed = float(np.linalg.norm(vel))
    rel = np.asarray(now.target_pose[:2]) - uav[:2]
    fwd, left = body_frame(rel[0], rel[1], uav[3])
    if speed < 0.2:
        parts.append(f"the target is stopped, {bearing_words(fwd, left)} of the drone.")
    else:
        heading = math.atan2(vel[1], vel[0])
        vf, vl = body_frame(vel[0], vel[1], uav[3])
        parts.append(
            f"it walks {compass(heading)} at {speed:.1f} m/s, moving {bearing_words(vf, vl)}."
        )

    ref = frames[last] if last is not None else now
    elapsed = (end - (last if last is not None else end)) * FRAME_DT
    expected = np.asarray(ref.target_pose[:2]) + vel * elapsed
    rel = expected - uav[:2]
    fwd, left = body_frame(rel[0], rel[1], uav[3])
    dist = math.hypot(float(rel[0]), float(rel[1]))
    parts.append(f"it should now be about {dist:.0f} m away, {bearing_words(fwd, left)}.")

    step = np.asarray(chunk[0], np.float64)
    total = np.asarray(chunk, np.float64).sum(0)
    f, lft = body_frame(step[0], step[1], uav[3])
    moves = []
    if abs(f) >= 0.5:
        moves.append(f"{'forward' if f > 0 else 'backward'} {abs(f):.0f} m")
    if abs(lft) >= 0.5:
        moves.append(f"{'left' if lft > 0 else 'right'} {abs(lft):.0f} m")
    if abs(step[2]) >= 0.5:
        moves.append(f"{'climb' if step[2] > 0 else 'descend'} {abs(step[2]):.0f} m")
    turn = math.degrees(float(total[3]))
    if abs(turn) >= 5:
        moves.append(f"turn {'left' if turn > 0 else 'right'} {abs(turn):.0f} degrees")
    plan = ", ".join(moves) if moves else "hold position"
    goal = "keep the line of sight" if now.visible else "recover the line of sight"
    parts.append(f"plan: {plan}, {goal}, keep {STANDOFF_M:.0f} m.")
    return " ".join(parts)
