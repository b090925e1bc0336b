"""Turn a CityLayout into PyBullet bodies, keep a registry of what each body is, and a
clearance height map for the planner."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pybullet as pb

from .layout import CityLayout, Part, Prop
from .textures import TextureCache, building_visual, mesh_lists

# Collision filter groups. Rays of the visibility test use RAY_MASK, so they ignore the
# target (its own bodies never block it) and the UAV (the camera sits inside it).
GROUP_WORLD = 1
GROUP_PEDESTRIAN = 2
GROUP_TARGET = 4
GROUP_UAV = 8
RAY_MASK = GROUP_WORLD | GROUP_PEDESTRIAN
# Every body's own mask must include bit 1: Bullet also tests the ray callback's group
# (1 by default) against the body's mask.
BODY_MASK = 0xFF


@dataclass
class BodyInfo:
    kind: str
    name: str


@dataclass
class HeightMap:
    """Max obstacle top (m) on a regular xy grid; ``inflated`` adds a clearance radius."""

    origin: tuple[float, float]
    resolution: float
    top: np.ndarray  # (nx, ny) float32
    inflated: np.ndarray  # (nx, ny) float32

    def cells(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ij = np.floor((np.asarray(xy) - np.asarray(self.origin)) / self.resolution).astype(np.int64)
        i = np.clip(ij[..., 0], 0, self.top.shape[0] - 1)
        j = np.clip(ij[..., 1], 0, self.top.shape[1] - 1)
        return i, j

    def clearance_top(self, xy: np.ndarray) -> np.ndarray:
        """(...,) obstacle top within the clearance radius of each (..., 2) point."""
        i, j = self.cells(xy)
        return self.inflated[i, j]


@dataclass
class Scene:
    layout: CityLayout
    client: int
    bodies: dict[int, BodyInfo] = field(default_factory=dict)
    heightmap: HeightMap | None = None

    def info(self, body_id: int) -> BodyInfo | None:
        return self.bodies.get(body_id)


def _quat(yaw: float):
    return pb.getQuaternionFromEuler((0.0, 0.0, yaw))


def _shape_kwargs(parts: list[Part], visual: bool) -> dict:
    types, radii, halfs, lengths, offsets, colours = [], [], [], [], [], []
    for part in parts:
        if part.shape == "box":
            types.append(pb.GEOM_BOX)
            halfs.append(list(part.size))
            radii.append(0.0)
            lengths.append(0.0)
        elif part.shape == "cylinder":
            types.append(pb.GEOM_CYLINDER)
            radii.append(part.size[0])
            lengths.append(part.size[1])
            halfs.append([0.0, 0.0, 0.0])
        elif part.shape == "sphere":
            types.append(pb.GEOM_SPHERE)
            radii.append(part.size[0])
            lengths.append(0.0)
            halfs.append([0.0, 0.0, 0.0])
        else:
            raise ValueError(f"unknown part shape {part.shape!r}")
        offsets.append(list(part.offset))
        colours.append(list(part.rgba))
    kw = dict(shapeTypes=types, radii=radii, halfExtents=halfs, lengths=lengths)
    if visual:
        kw.update(visualFramePositions=offsets, rgbaColors=colours)
    else:
        kw.update(collisionFramePositions=offsets)
    return kw


def spawn_prop(prop: Prop, client: int, textures: TextureCache | None = None) -> int:
    """One body per prop. Buildings get a windowed shell mesh when ``textures`` is given
    (their collision shape is the same boxes either way)."""
    if prop.kind == "building" and textures is not None:
        boxes = [(part.offset, part.size) for part in prop.parts]
        visual = building_visual(boxes, prop.parts[0].rgba, client)
    else:
        visual = pb.createVisualShapeArray(
            **_shape_kwargs(prop.parts, True), physicsClientId=client
        )
    collision = -1
    if prop.collide:
        collision = pb.createCollisionShapeArray(
            **_shape_kwargs(prop.parts, False), physicsClientId=client
        )
    body = pb.createMultiBody(
        baseMass=0.0,
        baseCollisionShapeIndex=collision,
        baseVisualShapeIndex=visual,
        basePosition=prop.position,
        baseOrientation=_quat(prop.yaw),
        physicsClientId=client,
    )
    if prop.collide:
        pb.setCollisionFilterGroupMask(body, -1, GROUP_WORLD, BODY_MASK, physicsClientId=client)
    if prop.kind == "building" and textures is not None:
        pb.changeVisualShape(body, -1, textureUniqueId=textures.atlas(), physicsClientId=client)
    return body


def build_scene(layout: CityLayout, client: int) -> Scene:
    """Spawn every prop. Flat ground tiles ("quad" parts) are merged into one single-sided
    mesh per colour, cut into small cells: TinyRenderer's cost grows with the screen
    bounding box of every triangle and with overdraw, and box slabs double both."""
    scene = Scene(layout, client)
    textures = TextureCache(client)
    quads: dict[tuple, list[tuple[float, float, float, float, float]]] = {}
    for prop in layout.props:
        if all(part.shape == "quad" for part in prop.parts):
            for part in prop.parts:
                cx = prop.position[0] + part.offset[0]
                cy = prop.position[1] + part.offset[1]
                hx, hy = part.size
                quads.setdefault(part.rgba, []).append(
                    (cx - hx, cx + hx, cy - hy, cy + hy, part.offset[2])
                )
            continue
        body = spawn_prop(prop, client, textures)
        scene.bodies[body] = BodyInfo(prop.kind, prop.name)
    for rgba, rects in quads.items():
        spawn_ground_mesh(rects, rgba, client)
    scene.heightmap = build_heightmap(layout)
    return scene


def spawn_ground_mesh(rects, rgba, client: int, cell: float = 15.0) -> int:
    """One visual-only mesh of upward-facing rectangles (x0, x1, y0, y1, z)."""

    def build():
        vertices: list[list[float]] = []
        indices: list[int] = []
        for x0, x1, y0, y1, z in rects:
            nx = max(1, int(math.ceil((x1 - x0) / cell)))
            ny = max(1, int(math.ceil((y1 - y0) / cell)))
            gx = np.linspace(x0, x1, nx + 1)
            gy = np.linspace(y0, y1, ny + 1)
            for a in range(nx):
                for b in range(ny):
                    k = len(vertices)
                    vertices += [
                        [gx[a], gy[b], z],
                        [gx[a + 1], gy[b], z],
                        [gx[a + 1], gy[b + 1], z],
                        [gx[a], gy[b + 1], z],
                    ]
                    indices += [k, k + 1, k + 2, k, k + 2, k + 3]
        vertices = [[float(v) for v in vert] for vert in vertices]
        return vertices, indices, [[0.0, 0.0, 1.0]] * len(vertices), [[0.0, 0.0]] * len(vertices)

    key = ("ground", cell, tuple(tuple(float(v) for v in r) for r in rects))
    vertices, indices, normals, uvs = mesh_lists(key, build)  # see textures.mesh_lists
    visual = pb.createVisualShape(
        pb.GEOM_MESH,
        vertices=vertices,
        indices=indices,
        normals=normals,
        uvs=uvs,
        rgbaColor=list(rgba),
        physicsClientId=client,
    )
    return pb.createMultiBody(0.0, -1, visual, [0, 0, 0], physicsClientId=client)


def prop_boxes(prop: Prop) -> list[tuple[float, float, float, float, float]]:
    """World AABBs (xmin, xmax, ymin, ymax, top) of the parts of one prop."""
    c, s = math.cos(prop.yaw), math.sin(prop.yaw)
    out = []
    for part in prop.parts:
        ox, oy, oz = part.offset
        wx = prop.position[0] + c * ox - s * oy
        wy = prop.position[1] + s * ox + c * oy
        if part.shape == "box":
            hx, hy, hz = part.size
            ex = abs(c) * hx + abs(s) * hy
            ey = abs(s) * hx + abs(c) * hy
        elif part.shape == "cylinder":
            ex = ey = part.size[0]
            hz = part.size[1] / 2
        else:
            ex = ey = hz = part.size[0]
        out.append((wx - ex, wx + ex, wy - ey, wy + ey, prop.position[2] + oz + hz))
    return out


def build_heightmap(
    layout: CityLayout, resolution: float = 1.0, clearance: float = 3.0
) -> HeightMap:
    xmin, xmax, ymin, ymax = layout.bounds
    nx = int(math.ceil((xmax - xmin) / resolution))
    ny = int(math.ceil((ymax - ymin) / resolution))
    top = np.zeros((nx, ny), dtype=np.float32)
    for prop in layout.collidable():
        for x0, x1, y0, y1, z1 in prop_boxes(prop):
            i0 = max(0, int(math.floor((x0 - xmin) / resolution)))
            i1 = min(nx, int(math.ceil((x1 - xmin) / resolution)))
            j0 = max(0, int(math.floor((y0 - ymin) / resolution)))
            j1 = min(ny, int(math.ceil((y1 - ymin) / resolution)))
            if i1 > i0 and j1 > j0:
                np.maximum(top[i0:i1, j0:j1], z1, out=top[i0:i1, j0:j1])
    r = int(math.ceil(clearance / resolution))
    inflated = top.copy()
    padded = np.pad(top, r)
    for di in range(-r, r + 1):
        for dj in range(-r, r + 1):
            if di * di + dj * dj <= r * r:
                np.maximum(
                    inflated, padded[r + di : r + di + nx, r + dj : r + dj + ny], out=inflated
                )
    return HeightMap((xmin, ymin), resolution, top, inflated)
