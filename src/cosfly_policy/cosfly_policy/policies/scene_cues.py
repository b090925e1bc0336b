"""Two things the trail-pursuit prior reads of the current frame: how open the skyline is,
and on which side of the target's walking line the road lies.

Why: the prior flies over the walking line. Where the street is lined with tall facades
that is the only free air, but where the houses are low the kerb trees stand between the
walking line and the road, and a follower over the line (or over the road) looks down the
row of canopies (docs/model-card.md, "The unseen gap"). There the target is seen from the
block side of the line, above the yards, and low houses leave that air free at a safe
height. Both cues are cheap and geometric:

- **Sky** is what the renderer paints where no surface is hit (camera.py: a vertical
  blue gradient). The camera's pitch is fixed, so the rows above the horizon show only
  what rises above the camera: the fraction of sky there, in one image half, says whether
  anything on that side is taller than the UAV flies.
- **Asphalt** pixels (dark, unsaturated grey) are back-projected through the camera
  model onto the ground plane; their lateral coordinate relative to the target's walking
  line says on which side the road is (the block is on the other).

Pure numpy on a strided grid of pixels (160 x 90 for the 640 x 360 camera): about 3 ms.
A black frame (pixel-free runs) has neither sky nor asphalt, so both cues stay silent.
The thresholds are the simulator's colours (camera.py's sky, layout.py's ROAD); on real
imagery a segmentation network would answer the same two questions.
"""

from __future__ import annotations

import math

import numpy as np
from cosfly_sim.camera import DEFAULT_CAMERA, CameraIntrinsics, pixel_rays
from cosfly_sim.limits import IMAGE_WIDTH

from cosfly_policy.models.cosfly_vla.processing import SCENE_FEATURES

STRIDE = 4  # camera pixels between samples in both directions


def _samples(image: np.ndarray) -> np.ndarray:
    """(H/STRIDE, W/STRIDE, 3) int16: the sampled pixels, the same grid for the camera's
    frame and for a model view of it (``Window.view_scale``) as coarse as one sample per
    view pixel."""
    scale = IMAGE_WIDTH // image.shape[1]
    if STRIDE % scale:
        raise ValueError(f"a {image.shape[1]}-pixel-wide view is too coarse for the cues")
    step = STRIDE // scale
    return image[step // 2 :: step, step // 2 :: step].astype(np.int16)


def sky_mask(image: np.ndarray) -> np.ndarray:
    """(h, w) bool: sampled pixels painted as sky (blue, brighter than any facade blue)."""
    px = _samples(image)
    r, g, b = px[..., 0], px[..., 1], px[..., 2]
    return (b - r > 25) & (b > 180) & (g > r)


def asphalt_mask(image: np.ndarray) -> np.ndarray:
    """(h, w) bool: sampled pixels of road surface (dark grey, unsaturated)."""
    px = _samples(image)
    hi, lo = px.max(-1), px.min(-1)
    return (hi - lo <= 12) & (hi >= 50) & (hi <= 110)


def horizon_row(camera: CameraIntrinsics = DEFAULT_CAMERA) -> float:
    """The image row of the horizon (pixels): the camera is pitched down by a fixed angle,
    so whatever shows above this row is taller than the camera, at any distance."""
    return camera.cy - camera.fy * math.tan(camera.pitch)


def skyline_openness(
    image: np.ndarray, camera: CameraIntrinsics = DEFAULT_CAMERA
) -> tuple[float, float]:
    """(left, right): the fraction of sky above the horizon in each image half; 1 where
    nothing on that side rises above the camera."""
    sky = sky_mask(image)
    rows = max(1, int(math.ceil((horizon_row(camera) - STRIDE // 2) / STRIDE)))
    top = sky[:rows]
    half = top.shape[1] // 2
    return float(top[:, :half].mean()), float(top[:, half:].mean())


def ground_points(
    mask: np.ndarray, pose: np.ndarray, camera: CameraIntrinsics = DEFAULT_CAMERA
) -> np.ndarray:
    """(N, 2) map xy where the sampled pixels in ``mask`` meet the ground plane z = 0."""
    rows, cols = np.nonzero(mask)
    ray = pixel_rays(pose, cols * STRIDE + STRIDE // 2, rows * STRIDE + STRIDE // 2, camera)
    down = ray[:, 2] < -1e-3
    t = -float(pose[2]) / ray[down, 2]
    return np.asarray(pose[:2], np.float64)[None] + t[:, None] * ray[down, :2]


def road_side(
    image: np.ndarray,
    pose: np.ndarray,
    target_xy: np.ndarray,
    direction: np.ndarray,
    along: tuple[float, float] = (-15.0, 5.0),
    lateral: tuple[float, float] = (1.0, 14.0),
) -> tuple[float, int]:
    """(score, count): the mean side (+1 left, -1 right of ``direction``) of the asphalt on
    the ground beside the target (``along`` m behind / ahead of it, ``lateral`` m off its
    walking line), and how many sampled pixels it rests on."""
    norm = float(np.hypot(*direction))
    if norm < 1e-9:
        return 0.0, 0
    d = np.asarray(direction, np.float64) / norm
    left = np.array([-d[1], d[0]])
    rel = ground_points(asphalt_mask(image), pose) - np.asarray(target_xy, np.float64)[None]
    al, la = rel @ d, rel @ left
    keep = (al > along[0]) & (al < along[1]) & (np.abs(la) > lateral[0]) & (np.abs(la) < lateral[1])
    if not keep.any():
        return 0.0, 0
    return float(np.sign(la[keep]).mean()), int(keep.sum())


def image_side(pose: np.ndarray, direction: np.ndarray) -> float:
    """+1 when the image's left half looks to the left of ``direction``, -1 when the UAV
    faces against it (the halves swap), 0 when it looks across it."""
    yaw = float(pose[3])
    c = math.cos(yaw) * direction[0] + math.sin(yaw) * direction[1]
    n = float(np.hypot(*direction))
    if n < 1e-9 or abs(c) < 0.5 * n:
        return 0.0
    return 1.0 if c > 0 else -1.0


def scene_reading(
    image: np.ndarray,
    pose: np.ndarray,
    target_xy: np.ndarray,
    direction: np.ndarray,
    min_pixels: int = 20,
) -> np.ndarray:
    """(len(SCENE_FEATURES),) float32, in that order: where the road and the low skyline
    are beside a target walking along ``direction`` at ``target_xy``, as seen in ``image``
    from ``pose``. A frame with neither sky nor asphalt (pixel-free runs) reads all zeros."""
    pose = np.asarray(pose, np.float64)
    score, count = road_side(image, pose, target_xy, direction)
    if count < min_pixels:
        score = 0.0
    left, right = skyline_openness(image)
    block = -float(np.sign(score)) if abs(score) > 0.2 else 0.0
    half = block * image_side(pose, direction)
    sky = (left if half > 0 else right) if half != 0.0 else 0.0
    values = (score, min(count, 200) / 200.0, left, right, half, half * sky, half * (sky >= 0.5))
    return np.asarray(values, np.float32)


__all__ = [
    "SCENE_FEATURES",
    "asphalt_mask",
    "ground_points",
    "horizon_row",
    "image_side",
    "road_side",
    "scene_reading",
    "sky_mask",
    "skyline_openness",
]
