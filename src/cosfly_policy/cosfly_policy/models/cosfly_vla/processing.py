"""The one place that converts wire units to model units and back.

Wire (REP-103, interface.Window / Prediction): metres, radians, map frame, 640x360 uint8
RGB frames, boxes on the 0-1000 grid. Model: degrees for yaw, boxes as b/1000, the action
chunk normalised per dimension by ``ActionScales`` (5 m, 5 m, 2 m, 30 deg), frames as
float tensors in [0, 1]. The training data pipeline and the tracker both call
``process_window`` on the live 640x360 frames, so what the model sees is identical in both.

State tokens (one row per input frame k, oldest first; ``STATE_FEATURES`` names them):
the pose relative to the current (newest) pose, divided by the action scales, the absolute
heading as sin/cos (the action deltas are world-frame, so the model needs the heading to
map egocentric evidence to map-frame motion), the altitude / 30 m, the frame's box / 1000
with a known flag, its visibility flag, and a flag on the current frame (whose box and
visibility are what the model predicts, so they are zero there).

Small targets: a 1.75 m pedestrian at the 28 m stand-off is ~20 px tall at 640x360 and
~5 px after the 4x downscale. The crop (``crop_size`` px square, full resolution, from the
current frame, centred on the most recent known box) keeps it at native resolution; 96 px
covers the target's inter-frame image motion at the stand-off (walking 1.6 m/s for 0.5 s
is ~9 px, a 12 deg/s yaw for 0.5 s is ~43 px).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from cosfly_sim.limits import ACTION_HORIZON, BOX_GRID, IMAGE_HEIGHT, IMAGE_WIDTH

from cosfly_policy.interface import Window
from cosfly_policy.models.cosfly_vla.configuration import ActionScales, ProcessingConfig

STATE_FEATURES = (
    "rel_dx", "rel_dy", "rel_dz", "rel_dyaw", "sin_yaw", "cos_yaw", "altitude",
    "box_x1", "box_y1", "box_x2", "box_y2", "box_known", "visible", "is_current",
)  # fmt: skip
TARGET_FEATURES = ("tgt_x", "tgt_y", "tgt_vx", "tgt_vy", "tgt_hidden", "tgt_seen")
ALTITUDE_SCALE_M = 30.0
TARGET_RANGE_SCALE_M = 30.0
TARGET_SPEED_SCALE = 2.0  # m/s
HIDDEN_SCALE_S = 10.0
# The scene reading (ProcessingConfig.scene_inputs; policies/scene_cues.scene_reading): the
# prior's two cues read off the newest frame alone, so that a cached decision gives it back.
SCENE_FEATURES = (
    "road_side",  # +1 the road is left of the walking line, -1 right (0: too few pixels)
    "road_pixels",  # sampled asphalt pixels it rests on, of 200
    "sky_left",  # sky above the horizon in the image's left half
    "sky_right",  # ... and in its right half
    "block_left",  # +1 the block side is on the image's left (the UAV's left), -1 right
    "block_sky",  # block_left x the sky on that half
    "open_left",  # block_left where that sky is at least half: the open side
)


def num_state_features(cfg: ProcessingConfig) -> int:
    return len(STATE_FEATURES) + (len(TARGET_FEATURES) if cfg.target_features else 0)


def num_scene_features(cfg: ProcessingConfig) -> int:
    return len(SCENE_FEATURES) if cfg.scene_inputs else 0


def rotate_xy(xy: np.ndarray, angle: float) -> np.ndarray:
    """(..., 2) vectors rotated by ``angle`` rad (counter-clockwise)."""
    c, s = math.cos(angle), math.sin(angle)
    xy = np.asarray(xy, np.float64)
    return np.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)


def rotate_chunk(chunk: np.ndarray, angle: float) -> np.ndarray:
    """(..., 4) deltas with their dx, dy rotated by ``angle`` rad: -yaw takes map-frame
    deltas to the frame of heading yaw (x forward, y left), +yaw back."""
    out = np.array(chunk, np.float64, copy=True)
    out[..., :2] = rotate_xy(out[..., :2], angle)
    return out


@dataclass
class PriorInputs:
    """What the action prior contributes to one decision (wire units, map frame).

    chunk: (H_a, 4) the prior's chunk (zeros if ``prior`` is "none" or nothing was seen);
    target: (2,) estimated target xy; velocity: (2,) m/s; hidden_s: seconds since seen;
    seen: whether the target was ever seen (else the other fields are zeros)."""

    chunk: np.ndarray
    target: np.ndarray
    velocity: np.ndarray
    hidden_s: float
    seen: bool

    @staticmethod
    def empty(horizon: int = ACTION_HORIZON) -> PriorInputs:
        return PriorInputs(np.zeros((horizon, 4)), np.zeros(2), np.zeros(2), 0.0, False)


def yaw_to_model(yaw_rad: np.ndarray | torch.Tensor | float):
    """Radians (wire) -> degrees (model). The only radians->degrees conversion."""
    return yaw_rad * (180.0 / math.pi)


def yaw_to_wire(yaw_deg: np.ndarray | torch.Tensor | float):
    """Degrees (model) -> radians (wire). The only degrees->radians conversion."""
    return yaw_deg * (math.pi / 180.0)


def _wrap_deg(deg: np.ndarray) -> np.ndarray:
    return (deg + 180.0) % 360.0 - 180.0


@dataclass
class ActionNormaliser:
    """Maps wire chunks (H_a, 4) in m, m, m, rad to the model's [-1, 1] scale and back."""

    scales: tuple[float, float, float, float] = ActionScales().as_tuple()

    def to_model(self, chunk: np.ndarray) -> torch.Tensor:
        """(..., 4) wire chunk -> (..., 4) float32 normalised tensor."""
        chunk = np.asarray(chunk, np.float64)
        model_units = np.concatenate([chunk[..., :3], yaw_to_model(chunk[..., 3:4])], axis=-1)
        return torch.from_numpy(model_units / np.asarray(self.scales)).float()

    def to_wire(self, normalised: torch.Tensor) -> np.ndarray:
        """(..., 4) normalised tensor -> (..., 4) float32 wire chunk (m and rad)."""
        model_units = normalised.detach().double().cpu().numpy() * np.asarray(self.scales)
        wire = np.concatenate([model_units[..., :3], yaw_to_wire(model_units[..., 3:4])], -1)
        return wire.astype(np.float32)

    def to_dict(self) -> dict:
        return {"scales": list(self.scales)}

    @staticmethod
    def from_dict(data: dict) -> ActionNormaliser:
        return ActionNormaliser(tuple(float(s) for s in data["scales"]))


@dataclass
class ModelInputs:
    """A batch of processed observations (see backbone.BackboneInputs for shapes)."""

    frames: torch.Tensor  # (B, K, 3, h, w) float32 in [0, 1]
    crop: torch.Tensor  # (B, 3, c, c) float32 in [0, 1]
    crop_box: torch.Tensor  # (B, 5): x1 y1 x2 y2 on the 0-1 grid, centred-on-known-box flag
    state: torch.Tensor  # (B, K, len(STATE_FEATURES)) float32
    state_text: list[str]
    prompt: list[str]
    scene: torch.Tensor | None = None  # (B, len(SCENE_FEATURES)) with cfg.scene_inputs

    def to(self, device: torch.device | str) -> ModelInputs:
        scene = None if self.scene is None else self.scene.to(device)
        return ModelInputs(
            self.frames.to(device), self.crop.to(device), self.crop_box.to(device),
            self.state.to(device), self.state_text, self.prompt, scene,
        )  # fmt: skip


@dataclass
class Targets:
    """Supervision of a batch, in model units."""

    chunk: torch.Tensor  # (B, H_a, 4) normalised action chunk
    box: torch.Tensor  # (B, 4) b/1000
    box_valid: torch.Tensor  # (B,) 1 where the current box is known (non-empty)
    visible: torch.Tensor  # (B,) 0/1
    weight: torch.Tensor  # (B,) curriculum bucket weight w(g_i)
    think: list[str | None] | None = None  # reasoning traces for the CoT stage


def last_known_box(boxes: np.ndarray) -> np.ndarray | None:
    """The most recent non-empty box of (K-1, 4) previous boxes (0-1000 grid), or None."""
    for box in boxes[::-1]:
        if box[2] > box[0] and box[3] > box[1]:
            return box
    return None


def crop_origin(box: np.ndarray | None, size: int) -> tuple[int, int]:
    """(x0, y0) camera pixels of the size x size crop centred on ``box`` (0-1000 grid; the
    image centre without one), kept inside the image."""
    if box is None:
        cx, cy = IMAGE_WIDTH / 2, IMAGE_HEIGHT / 2
    else:
        cx = (box[0] + box[2]) / 2 * IMAGE_WIDTH / BOX_GRID
        cy = (box[1] + box[3]) / 2 * IMAGE_HEIGHT / BOX_GRID
    x0 = int(np.clip(round(cx - size / 2), 0, IMAGE_WIDTH - size))
    y0 = int(np.clip(round(cy - size / 2), 0, IMAGE_HEIGHT - size))
    return x0, y0


def frames_to_model(frames: np.ndarray, cfg: ProcessingConfig) -> torch.Tensor:
    """(K, H, W, 3) uint8, the camera's 360x640 or a model view of it -> (K, 3, h, w)
    float32 in [0, 1] by area averaging."""
    h, w = cfg.frame_size
    height, width = frames.shape[1:3]
    if height % h or width % w:
        raise ValueError(f"frame_size {cfg.frame_size} must divide the frames' {height}x{width}")
    x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).float()
    if (h, w) != (height, width):
        x = F.avg_pool2d(x, kernel_size=(height // h, width // w))
    return x.mul_(1.0 / 255.0)


def state_features(
    window: Window,
    scales: ActionScales,
    cfg: ProcessingConfig | None = None,
    prior: PriorInputs | None = None,
) -> np.ndarray:
    """(K, num_state_features(cfg)) float32 normalised state rows (module docstring).

    Egocentric (``cfg.egocentric``): the relative positions are rotated into the current
    heading frame, and sin/cos are of each frame's heading relative to the current one.
    Target features go on the current row only."""
    cfg = cfg or ProcessingConfig()
    poses = np.asarray(window.poses, np.float64)
    k = poses.shape[0]
    current = poses[-1]
    rows = np.zeros((k, num_state_features(cfg)), np.float64)
    rel = poses[:, :2] - current[:2]
    heading = poses[:, 3]
    if cfg.egocentric:
        rel = rotate_xy(rel, -float(current[3]))
        heading = heading - current[3]
    rows[:, 0] = rel[:, 0] / scales.dx
    rows[:, 1] = rel[:, 1] / scales.dy
    rows[:, 2] = (poses[:, 2] - current[2]) / scales.dz
    rows[:, 3] = _wrap_deg(yaw_to_model(poses[:, 3] - current[3])) / scales.dyaw_deg
    rows[:, 4] = np.sin(heading)
    rows[:, 5] = np.cos(heading)
    rows[:, 6] = poses[:, 2] / ALTITUDE_SCALE_M
    boxes = np.asarray(window.boxes, np.float64)
    rows[:-1, 7:11] = boxes / BOX_GRID
    rows[:-1, 11] = (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
    rows[:-1, 12] = np.asarray(window.visible, bool)
    rows[-1, 13] = 1.0
    if cfg.target_features and prior is not None and prior.seen:
        rel_t, vel = prior.target - current[:2], prior.velocity
        if cfg.egocentric:
            rel_t, vel = rotate_xy(rel_t, -float(current[3])), rotate_xy(vel, -float(current[3]))
        n = len(STATE_FEATURES)
        rows[-1, n : n + 2] = rel_t / TARGET_RANGE_SCALE_M
        rows[-1, n + 2 : n + 4] = vel / TARGET_SPEED_SCALE
        rows[-1, n + 4] = min(prior.hidden_s, 3 * HIDDEN_SCALE_S) / HIDDEN_SCALE_S
        rows[-1, n + 5] = 1.0
    return rows.astype(np.float32)


def chunk_to_model(
    chunk: np.ndarray,
    window_pose: np.ndarray,
    cfg: ProcessingConfig,
    prior: PriorInputs | None,
    normaliser: ActionNormaliser,
) -> torch.Tensor:
    """(H_a, 4) wire chunk (map frame) -> the normalised tensor the flow expert predicts:
    the residual over the prior (if any), in the heading frame (if egocentric)."""
    chunk = np.asarray(chunk, np.float64)
    if cfg.prior != "none" and prior is not None:
        chunk = chunk - prior.chunk
    if cfg.egocentric:
        chunk = rotate_chunk(chunk, -float(window_pose[3]))
    return normaliser.to_model(chunk)


def chunk_to_wire(
    model_chunk: torch.Tensor,
    window_pose: np.ndarray,
    cfg: ProcessingConfig,
    prior: PriorInputs | None,
    normaliser: ActionNormaliser,
) -> np.ndarray:
    """Inverse of ``chunk_to_model``: (H_a, 4) float32 map-frame wire chunk."""
    chunk = normaliser.to_wire(model_chunk).astype(np.float64)
    if cfg.egocentric:
        chunk = rotate_chunk(chunk, float(window_pose[3]))
    if cfg.prior != "none" and prior is not None:
        chunk = chunk + prior.chunk
    return chunk.astype(np.float32)


def state_text(window: Window) -> str:
    """The state history as words, for backbones that read it as text (Qwen)."""
    poses = np.asarray(window.poses, np.float64)
    k = poses.shape[0]
    lines = []
    for i in range(k):
        x, y, z, yaw = poses[i]
        line = f"frame {i - k + 1}: x {x:.1f} m, y {y:.1f} m, z {z:.1f} m, yaw "
        line += f"{float(_wrap_deg(yaw_to_model(yaw))):.0f} deg"
        if i < k - 1:
            b = window.boxes[i]
            seen = "visible" if window.visible[i] else "not visible"
            line += f", box [{b[0]:.0f}, {b[1]:.0f}, {b[2]:.0f}, {b[3]:.0f}], {seen}"
        lines.append(line + ".")
    return "\n".join(lines)


def process_window(
    window: Window,
    cfg: ProcessingConfig,
    scales: ActionScales | None = None,
    prior: PriorInputs | None = None,
) -> ModelInputs:
    """One ``interface.Window`` (wire units) -> a batch-of-one ``ModelInputs``.

    Raises ValueError (from ``Window.validate``) on a malformed window."""
    window.validate()
    scales = scales or ActionScales()
    frames = frames_to_model(window.frames, cfg)
    box = last_known_box(np.asarray(window.boxes))
    c = cfg.crop_size
    x0, y0 = crop_origin(box, c)
    if window.crop is None:
        pixels = window.frames[-1, y0 : y0 + c, x0 : x0 + c]
    elif window.crop.shape[:2] != (c, c) or tuple(window.crop_origin) != (x0, y0):
        raise ValueError(
            f"crop: expected {c}x{c} at {(x0, y0)} (the last known box), got "
            f"{window.crop.shape[1]}x{window.crop.shape[0]} at {tuple(window.crop_origin)}"
        )
    else:
        pixels = window.crop
    crop = torch.from_numpy(np.ascontiguousarray(pixels))
    crop = crop.permute(2, 0, 1).float().mul_(1.0 / 255.0)
    crop_box = torch.tensor(
        [x0 / IMAGE_WIDTH, y0 / IMAGE_HEIGHT, (x0 + c) / IMAGE_WIDTH, (y0 + c) / IMAGE_HEIGHT,
         float(box is not None)], dtype=torch.float32,
    )  # fmt: skip
    return ModelInputs(
        frames=frames.unsqueeze(0),
        crop=crop.unsqueeze(0),
        crop_box=crop_box.unsqueeze(0),
        state=torch.from_numpy(state_features(window, scales, cfg, prior)).unsqueeze(0),
        state_text=[state_text(window)],
        prompt=[window.prompt],
        scene=scene_features(window.frames[-1], window.poses[-1], prior)
        if cfg.scene_inputs
        else None,
    )


def scene_features(image: np.ndarray, pose: np.ndarray, prior: PriorInputs | None) -> torch.Tensor:
    """(1, len(SCENE_FEATURES)): the scene reading (policies/scene_cues.scene_reading) of
    one frame (H, W, 3) uint8 from ``pose`` (4,), beside the prior's target estimate and
    walking direction; zeros before the target was seen or while its speed is under
    0.2 m/s (no walking line)."""
    # Deferred: the cues back-project through the camera model, whose module loads pybullet.
    from cosfly_policy.policies.scene_cues import scene_reading

    values = np.zeros(len(SCENE_FEATURES), np.float32)
    if prior is not None and prior.seen and float(np.hypot(*prior.velocity)) >= 0.2:
        values = scene_reading(image, pose, prior.target, prior.velocity)
    return torch.from_numpy(values).unsqueeze(0)


def make_targets(
    chunk: np.ndarray,
    box: np.ndarray,
    visible: bool,
    weight: float = 1.0,
    think: str | None = None,
    normaliser: ActionNormaliser | None = None,
) -> Targets:
    """Batch-of-one targets from wire units: chunk (H_a, 4) m/rad, box (4,) 0-1000 grid."""
    normaliser = normaliser or ActionNormaliser()
    box = np.asarray(box, np.float32)
    valid = bool(box[2] > box[0] and box[3] > box[1])
    return Targets(
        chunk=normaliser.to_model(chunk).unsqueeze(0),
        box=torch.from_numpy(box / BOX_GRID).unsqueeze(0),
        box_valid=torch.tensor([float(valid)]),
        visible=torch.tensor([float(visible)]),
        weight=torch.tensor([float(weight)]),
        think=[think],
    )


def collate(items: Sequence[ModelInputs]) -> ModelInputs:
    return ModelInputs(
        frames=torch.cat([m.frames for m in items]),
        crop=torch.cat([m.crop for m in items]),
        crop_box=torch.cat([m.crop_box for m in items]),
        state=torch.cat([m.state for m in items]),
        state_text=[t for m in items for t in m.state_text],
        prompt=[p for m in items for p in m.prompt],
        scene=None if any(m.scene is None for m in items) else torch.cat([m.scene for m in items]),
    )


def collate_targets(items: Sequence[Targets]) -> Targets:
    thinks = [t for item in items for t in (item.think or [None] * item.chunk.shape[0])]
    return Targets(
        chunk=torch.cat([t.chunk for t in items]),
        box=torch.cat([t.box for t in items]),
        box_valid=torch.cat([t.box_valid for t in items]),
        visible=torch.cat([t.visible for t in items]),
        weight=torch.cat([t.weight for t in items]),
        think=thinks,
    )
