"""The UAV's egocentric camera: 640x360 RGB, 90 deg horizontal FOV, fixed downward pitch.

PyBullet's ``computeProjectionMatrixFOV`` takes the *vertical* field of view, derived here
from the horizontal one. The camera sits at the UAV position and looks along its yaw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as pb

from .limits import IMAGE_HEIGHT, IMAGE_WIDTH


@dataclass(frozen=True)
class CameraIntrinsics:
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    pitch: float  # rad, downward tilt of the optical axis below the horizon
    hfov: float  # rad
    vfov: float  # rad
    near: float
    far: float

    def k_matrix(self) -> np.ndarray:
        """(3, 3) pinhole matrix, as in sensor_msgs/CameraInfo.k."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])


def make_intrinsics(
    width: int = IMAGE_WIDTH,
    height: int = IMAGE_HEIGHT,
    hfov_deg: float = 90.0,
    pitch_deg: float = 25.0,
    near: float = 0.5,
    far: float = 260.0,
) -> CameraIntrinsics:
    hfov = math.radians(hfov_deg)
    fx = (width / 2) / math.tan(hfov / 2)
    fy = fx  # square pixels
    vfov = 2 * math.atan((height / 2) / fy)
    return CameraIntrinsics(
        fx, fy, width / 2, height / 2, width, height, math.radians(pitch_deg), hfov, vfov, near, far
    )


DEFAULT_CAMERA = make_intrinsics()


def camera_axes(yaw: float, pitch: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit forward, right and up vectors (map frame) of the optical axis."""
    cp, sp, cy, sy = math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    forward = np.array([cp * cy, cp * sy, -sp])
    right = np.array([sy, -cy, 0.0])
    up = np.cross(right, forward)
    return forward, right, up


def pixel_rays(
    pose: np.ndarray, u: np.ndarray, v: np.ndarray, intrinsics: CameraIntrinsics
) -> np.ndarray:
    """(N, 3) map-frame directions (not normalised) through pixels (u, v) of the camera at
    ``pose``: the inverse of ``Camera.project`` up to depth."""
    forward, right, up = camera_axes(float(pose[3]), intrinsics.pitch)
    a = (np.asarray(u, np.float64) - intrinsics.cx) / intrinsics.fx
    b = (intrinsics.cy - np.asarray(v, np.float64)) / intrinsics.fy
    return forward[None] + a[:, None] * right[None] + b[:, None] * up[None]


class Camera:
    def __init__(self, client: int, intrinsics: CameraIntrinsics = DEFAULT_CAMERA):
        self.client = client
        self.k = intrinsics
        aspect = intrinsics.width / intrinsics.height
        self.projection = pb.computeProjectionMatrixFOV(
            math.degrees(intrinsics.vfov), aspect, intrinsics.near, intrinsics.far
        )
        fade = np.linspace(0.0, 1.0, intrinsics.height)[:, None]
        top, horizon = np.array([110, 160, 220]), np.array([200, 220, 235])
        self._sky = (top * (1 - fade) + horizon * fade).astype(np.uint8)  # (H, 3) per row

    def view_matrix(self, pose: np.ndarray):
        x, y, z, yaw = (float(v) for v in pose[:4])
        forward, _, up = camera_axes(yaw, self.k.pitch)
        eye = np.array([x, y, z])
        return pb.computeViewMatrix(eye.tolist(), (eye + forward).tolist(), up.tolist())

    def render(self, pose: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 RGB seen from the UAV pose (x, y, z, yaw)."""
        return self._draw(pose, self.k.width, self.k.height, self.projection, 0.0, 1.0)

    def render_view(self, pose: np.ndarray, width: int, height: int) -> np.ndarray:
        """(height, width, 3) uint8: the whole field of view at a lower resolution, one ray
        through the centre of each ``W / width`` x ``H / height`` block of camera pixels
        (what the model's downscaled frames are made of, at a fraction of the cost)."""
        if self.k.width % width or self.k.height % height:
            raise ValueError(f"view {width}x{height} must divide {self.k.width}x{self.k.height}")
        scale = self.k.height / height
        return self._draw(pose, width, height, self.projection, scale / 2 - 0.5, scale)

    def render_region(self, pose: np.ndarray, x0: int, y0: int, width: int, height: int):
        """(height, width, 3) uint8: camera pixels [x0, x0 + width) x [y0, y0 + height) at
        full resolution, through an off-axis frustum (the model's crop, without the rest
        of the frame)."""
        k = self.k
        if x0 < 0 or y0 < 0 or x0 + width > k.width or y0 + height > k.height:
            raise ValueError(f"region {width}x{height} at ({x0}, {y0}) leaves the image")
        n = k.near
        projection = pb.computeProjectionMatrix(
            (x0 - k.cx) / k.fx * n, (x0 + width - k.cx) / k.fx * n,
            (k.cy - y0 - height) / k.fy * n, (k.cy - y0) / k.fy * n, n, k.far,
        )  # fmt: skip
        return self._draw(pose, width, height, projection, float(y0), 1.0)

    def _draw(self, pose, width: int, height: int, projection, row0: float, row_step: float):
        """Render through ``projection``; output row r is camera row row0 + r * row_step
        (for the sky gradient, which is painted per camera row)."""
        _, _, rgba, depth, _ = pb.getCameraImage(
            width,
            height,
            self.view_matrix(pose),
            projection,
            lightDirection=[0.4, 0.3, 1.0],
            lightColor=[1.0, 1.0, 0.97],
            lightAmbientCoeff=0.55,
            lightDiffuseCoeff=0.5,
            lightSpecularCoeff=0.05,
            shadow=0,
            renderer=pb.ER_TINY_RENDERER,
            flags=pb.ER_NO_SEGMENTATION_MASK,
            physicsClientId=self.client,
        )
        image = np.array(np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3])
        # TinyRenderer leaves empty pixels white: paint them as sky (a vertical gradient).
        sky = np.asarray(depth).reshape(height, width) >= 0.99999
        if sky.any():
            rows = np.nonzero(sky)[0]
            camera_rows = np.clip(np.rint(row0 + rows * row_step).astype(int), 0, self.k.height - 1)
            image[sky] = self._sky[camera_rows]
        return image

    def project(self, pose: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2) and depths (N,) of map points (N, 3)."""
        x, y, z, yaw = (float(v) for v in pose[:4])
        forward, right, up = camera_axes(yaw, self.k.pitch)
        rel = np.asarray(points, dtype=np.float64) - np.array([x, y, z])
        depth = rel @ forward
        safe = np.where(depth > 1e-6, depth, 1e-6)
        u = self.k.cx + self.k.fx * (rel @ right) / safe
        v = self.k.cy - self.k.fy * (rel @ up) / safe
        return np.stack([u, v], axis=-1), depth
