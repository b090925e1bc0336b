"""Spatially grounded CPT questions from simulator truth (paper section 4.3, "CPT").

The paper's CPT mixes internal UAV trajectories with six external aerial spatial-VL sets;
ours derives every question from the simulator over the same 5-frame windows the tracker
sees, so the answer is exact. One question per (frame, task), tasks rotating over the
frames of a trajectory so the mixture stays balanced:

- ``distance``: metres from the camera to the target;
- ``relative_position``: where the target is relative to the drone (ahead / left / right)
  and in the image;
- ``size``: the target box's height and width in pixels of the 640x360 image;
- ``grounding``: the target box on the 0-1000 grid;
- ``occlusion``: whether the target is hidden and which object occludes it (from the rays);
- ``occlusion_order``: which is nearer the camera, the occluder or the target;
- ``counting``: how many other pedestrians are in the image (decision-step frames only);
- ``caption``: a short description of the scene and the target's state.

Each returns (task, question, answer) or None when the frame cannot answer it (e.g. no
occluder for an occlusion-order question).
"""

from __future__ import annotations

import math

import numpy as np
from cosfly_sim.limits import IMAGE_HEIGHT, IMAGE_WIDTH

from cosfly_policy.training.records import FrameInfo
from cosfly_policy.training.teacher import bearing_words, body_frame, image_side, occluder

TASKS = (
    "distance", "relative_position", "size", "grounding", "occlusion", "occlusion_order",
    "counting", "caption",
)  # fmt: skip

ROLES = {
    "distance": "metric distance estimation",
    "relative_position": "aerial 3-D spatial relations",
    "size": "object size estimation",
    "grounding": "target box grounding",
    "occlusion": "occlusion and occluder recognition",
    "occlusion_order": "occlusion ordering (depth relations)",
    "counting": "counting pedestrians in view",
    "caption": "short scene captions",
}


def _box_px(bbox: list[float]) -> tuple[float, float]:
    return (bbox[2] - bbox[0]) * IMAGE_WIDTH / 1000.0, (bbox[3] - bbox[1]) * IMAGE_HEIGHT / 1000.0


def ask(task: str, frame: FrameInfo, target: str, family: str) -> tuple[str, str] | None:
    """(question, answer) about ``frame`` for ``task``; ``target`` is how the prompt names
    the target ("the pedestrian in the red jacket and dark trousers")."""
    in_view = frame.in_view and frame.bbox[2] > frame.bbox[0]
    uav = np.asarray(frame.uav_pose)
    rel = np.asarray(frame.target_pose[:2]) - uav[:2]
    if task == "distance":
        if not math.isfinite(frame.distance):
            return None
        return (f"how far is {target} from the camera?",
                f"about {frame.distance:.0f} metres.")  # fmt: skip
    if task == "relative_position":
        fwd, left = body_frame(float(rel[0]), float(rel[1]), float(uav[3]))
        where = bearing_words(fwd, left)
        answer = f"{target} is {where} of the drone"
        answer += f", {image_side(frame.bbox)}." if in_view else ", outside the view."
        return f"where is {target} relative to the drone?", answer
    if task == "size":
        if not in_view:
            return None
        w, h = _box_px(frame.bbox)
        return (f"how large is the box of {target} in the image?",
                f"{h:.0f} px tall and {w:.0f} px wide.")  # fmt: skip
    if task == "grounding":
        if not in_view:
            return f"where is {target} in the image?", "not in the image."
        b = [round(v) for v in frame.bbox]
        return f"where is {target} in the image?", f"box {b[0]} {b[1]} {b[2]} {b[3]}."
    if task == "occlusion":
        hit = occluder(frame)
        if hit is None:
            state = "visible, the line of sight is clear." if frame.visible else "not occluded."
            return f"is {target} occluded?", f"no, {state}"
        name, kind, n, _ = hit
        state = "hidden" if not frame.visible else "partially occluded"
        return (f"is {target} occluded?",
                f"yes, {state}: {n} of 5 rays are blocked by {name}, a {kind.replace('_', ' ')}.")  # fmt: skip
    if task == "occlusion_order":
        hit = occluder(frame)
        if hit is None or not math.isfinite(hit[3]) or not math.isfinite(frame.distance):
            return None
        name, _, _, dist = hit
        return (f"which is nearer to the camera, {name} or {target}?",
                f"{name}, at {dist:.0f} m, is in front of the target at {frame.distance:.0f} m.")  # fmt: skip
    if task == "counting":
        if frame.pedestrians_in_view < 0:
            return None
        n = frame.pedestrians_in_view
        return "how many other pedestrians are in the image?", f"{n}."
    if task == "caption":
        state = (
            "visible" if frame.visible else ("occluded" if frame.in_view else "outside the view")
        )
        answer = (f"a drone view of a {family} street from {frame.uav_pose[2]:.0f} m altitude; "
                  f"{target} is {state}, {frame.distance:.0f} m away.")  # fmt: skip
        return "describe the image.", answer
    raise ValueError(f"unknown CPT task {task!r}; known: {', '.join(TASKS)}")


def target_phrase(prompt: str) -> str:
    """'Follow the pedestrian in the red jacket.' -> 'the pedestrian in the red jacket'."""
    text = prompt.strip().rstrip(".")
    for verb in ("Follow ", "Track ", "follow ", "track "):
        if text.startswith(verb):
            return text[len(verb) :]
    return "the target"
