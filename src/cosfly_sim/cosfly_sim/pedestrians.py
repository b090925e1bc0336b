"""Pedestrians: articulated bodies (torso, head, hair, arms, legs) with clothing colours,
walking sidewalk routes with swinging legs and arms.

Each pedestrian is one PyBullet multibody: the base holds torso, head and hair; four
revolute links (two legs from the hips, two arms from the shoulders) swing about the
body's lateral axis in step with the distance walked. The target is in its own collision
group so the visibility rays ignore it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as pb

from .world.routes import RouteWalker
from .world.scene import BODY_MASK, GROUP_PEDESTRIAN, GROUP_TARGET

# Named clothing colours: the prompt names them, so they must look like their names.
COLOURS: dict[str, tuple[float, float, float]] = {
    "red": (0.82, 0.08, 0.08),
    "blue": (0.10, 0.25, 0.80),
    "green": (0.10, 0.55, 0.18),
    "yellow": (0.95, 0.82, 0.10),
    "orange": (0.95, 0.45, 0.05),
    "purple": (0.50, 0.15, 0.60),
    "white": (0.93, 0.93, 0.93),
    "black": (0.07, 0.07, 0.08),
    "grey": (0.50, 0.50, 0.52),
    "pink": (0.95, 0.50, 0.65),
    "brown": (0.45, 0.28, 0.14),
}
TOPS = ("jacket", "shirt", "hoodie", "coat", "sweater")
TOP_COLOURS = ("red", "blue", "green", "yellow", "orange", "purple", "white", "pink", "black")
BOTTOMS: dict[str, tuple[str, tuple[float, float, float]]] = {
    "dark trousers": ("dark", (0.12, 0.12, 0.16)),
    "blue jeans": ("blue", (0.20, 0.30, 0.52)),
    "grey trousers": ("grey", (0.45, 0.45, 0.47)),
    "khaki trousers": ("khaki", (0.70, 0.62, 0.42)),
    "black trousers": ("black", (0.06, 0.06, 0.06)),
}
SKIN = ((0.92, 0.76, 0.62), (0.78, 0.57, 0.42), (0.55, 0.38, 0.26), (0.98, 0.84, 0.72))
HAIR = ((0.10, 0.07, 0.05), (0.35, 0.22, 0.10), (0.75, 0.62, 0.35), (0.3, 0.3, 0.3))

# Body geometry (m). Heights of the visibility points come from here too.
HIP_Z = 0.88
SHOULDER_Z = 1.42
HEAD_Z = 1.62
LEG_HALF = (0.075, 0.08, 0.44)
ARM_HALF = (0.055, 0.055, 0.32)
TORSO_HALF = (0.13, 0.22, 0.30)
HEAD_RADIUS = 0.12
HEIGHT = 1.76


@dataclass(frozen=True)
class Appearance:
    top_colour: str
    top: str
    bottom: str  # a BOTTOMS key
    skin: int
    hair: int

    def describe(self) -> str:
        return f"the pedestrian in the {self.top_colour} {self.top} and {self.bottom}"

    def prompt(self) -> str:
        return f"Follow {self.describe()}."


def sample_appearance(rng: np.random.Generator, avoid_top: str | None = None) -> Appearance:
    tops = [c for c in TOP_COLOURS if c != avoid_top]
    return Appearance(
        top_colour=tops[int(rng.integers(len(tops)))],
        top=TOPS[int(rng.integers(len(TOPS)))],
        bottom=list(BOTTOMS)[int(rng.integers(len(BOTTOMS)))],
        skin=int(rng.integers(len(SKIN))),
        hair=int(rng.integers(len(HAIR))),
    )


class Pedestrian:
    """A walking body on a route. ``update(t)`` moves it to where it is at time t."""

    def __init__(
        self, client: int, appearance: Appearance, walker: RouteWalker, name: str, is_target: bool
    ):
        self.client = client
        self.appearance = appearance
        self.walker = walker
        self.name = name
        self.is_target = is_target
        self.body = self._spawn()
        self.pose = np.zeros(4)  # x, y, z, yaw of the ground point under the body

    def _spawn(self) -> int:
        a = self.appearance
        top = (*COLOURS[a.top_colour], 1.0)
        bottom = (*BOTTOMS[a.bottom][1], 1.0)
        skin = (*SKIN[a.skin], 1.0)
        hair = (*HAIR[a.hair], 1.0)
        c = self.client

        def box(half, offset, rgba):
            v = pb.createVisualShape(
                pb.GEOM_BOX,
                halfExtents=half,
                visualFramePosition=offset,
                rgbaColor=rgba,
                physicsClientId=c,
            )
            k = pb.createCollisionShape(
                pb.GEOM_BOX, halfExtents=half, collisionFramePosition=offset, physicsClientId=c
            )
            return v, k

        base_visual = pb.createVisualShapeArray(
            shapeTypes=[pb.GEOM_BOX, pb.GEOM_SPHERE, pb.GEOM_BOX],
            halfExtents=[list(TORSO_HALF), [0, 0, 0], [0.11, 0.115, 0.04]],
            radii=[0, HEAD_RADIUS, 0],
            visualFramePositions=[
                [0, 0, HIP_Z + TORSO_HALF[2]],
                [0, 0, HEAD_Z],
                [-0.01, 0, HEAD_Z + 0.1],
            ],
            rgbaColors=[list(top), list(skin), list(hair)],
            physicsClientId=c,
        )
        base_collision = pb.createCollisionShapeArray(
            shapeTypes=[pb.GEOM_BOX, pb.GEOM_SPHERE],
            halfExtents=[list(TORSO_HALF), [0, 0, 0]],
            radii=[0, HEAD_RADIUS],
            collisionFramePositions=[[0, 0, HIP_Z + TORSO_HALF[2]], [0, 0, HEAD_Z]],
            physicsClientId=c,
        )
        leg = box(LEG_HALF, [0, 0, -LEG_HALF[2]], bottom)
        leg2 = box(LEG_HALF, [0, 0, -LEG_HALF[2]], bottom)
        arm = box(ARM_HALF, [0, 0, -ARM_HALF[2]], top)
        arm2 = box(ARM_HALF, [0, 0, -ARM_HALF[2]], top)
        links = [leg, leg2, arm, arm2]
        body = pb.createMultiBody(
            baseMass=0.0,
            baseCollisionShapeIndex=base_collision,
            baseVisualShapeIndex=base_visual,
            basePosition=[0, 0, -50],
            linkMasses=[0.0] * 4,
            linkCollisionShapeIndices=[k for _, k in links],
            linkVisualShapeIndices=[v for v, _ in links],
            linkPositions=[
                [0, 0.1, HIP_Z],
                [0, -0.1, HIP_Z],
                [0, 0.28, SHOULDER_Z],
                [0, -0.28, SHOULDER_Z],
            ],
            linkOrientations=[[0, 0, 0, 1]] * 4,
            linkInertialFramePositions=[[0, 0, 0]] * 4,
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * 4,
            linkParentIndices=[0] * 4,
            linkJointTypes=[pb.JOINT_REVOLUTE] * 4,
            linkJointAxis=[[0, 1, 0]] * 4,
            physicsClientId=c,
        )
        group = GROUP_TARGET if self.is_target else GROUP_PEDESTRIAN
        for link in range(-1, 4):
            pb.setCollisionFilterGroupMask(body, link, group, BODY_MASK, physicsClientId=c)
        return body

    def update(self, t: float) -> np.ndarray:
        x, y, yaw, s, standing = self.walker.pose(t)
        self.pose = np.array([x, y, 0.0, yaw])
        c = self.client
        pb.resetBasePositionAndOrientation(
            self.body, [x, y, 0.0], pb.getQuaternionFromEuler([0, 0, yaw]), physicsClientId=c
        )
        # One stride (two steps) per 1.4 m; legs swing +-0.45 rad, arms opposite.
        phase = 0.0 if standing else math.sin(2 * math.pi * s / 1.4)
        swing = 0.45 * phase
        for link, angle in enumerate((swing, -swing, -0.6 * swing, 0.6 * swing)):
            pb.resetJointState(self.body, link, angle, physicsClientId=c)
        return self.pose

    def key_points(self, viewer_xy: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The five line-of-sight points (map): centre, head, feet, left, right.

        Left and right are the torso's sides as seen from the viewer (perpendicular to the
        horizontal viewing direction), so they stay the silhouette's sides whatever the
        walking direction."""
        x, y, _, yaw = self.pose
        if viewer_xy is not None:
            d = np.array([x, y]) - np.asarray(viewer_xy[:2], dtype=np.float64)
            n = np.linalg.norm(d)
            d = d / n if n > 1e-6 else np.array([math.cos(yaw), math.sin(yaw)])
        else:
            d = np.array([math.cos(yaw), math.sin(yaw)])
        lateral = np.array([-d[1], d[0]]) * 0.2  # left of the viewing direction
        mid_z = HIP_Z + 0.1
        return {
            "centre": np.array([x, y, mid_z]),
            "head": np.array([x, y, HEAD_Z]),
            "feet": np.array([x, y, 0.12]),
            "left": np.array([x + lateral[0], y + lateral[1], mid_z + 0.15]),
            "right": np.array([x - lateral[0], y - lateral[1], mid_z + 0.15]),
        }

    def silhouette(self) -> np.ndarray:
        """(16, 3) points bounding the body, for the projected truth box."""
        x, y, _, _ = self.pose
        r = 0.32
        angles = np.linspace(0, 2 * math.pi, 8, endpoint=False)
        ring = np.stack([x + r * np.cos(angles), y + r * np.sin(angles)], axis=1)
        low = np.concatenate([ring, np.zeros((8, 1))], axis=1)
        high = np.concatenate([ring, np.full((8, 1), HEIGHT)], axis=1)
        return np.concatenate([low, high], axis=0)
