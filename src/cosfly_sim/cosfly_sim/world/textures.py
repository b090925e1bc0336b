"""Facade textures (window grids) for TinyRenderer, and building meshes that use them.

PyBullet maps a texture onto a box's faces in its own way and TinyRenderer does not wrap
texture coordinates, so buildings get their own visual mesh (walls and roof, no hidden
floor): every wall samples the window atlas over as many window cells as fit its size
(about one window per 3.5 m), and the roof samples a plain strip. TinyRenderer multiplies
the greyscale atlas by the building colour. The atlas is a pure function of the code, so
frames stay deterministic; it is written once into the temp folder under a name taken from
its content and shared by every process.
"""

from __future__ import annotations

import hashlib
import io
import os
import tempfile
from pathlib import Path

import numpy as np
import pybullet as pb

WINDOW_PITCH_M = 3.5
ATLAS_WINDOWS = 16  # window cells along each axis of the atlas
CELL_PX = 16
_ATLAS: Path | None = None


def atlas_image() -> np.ndarray:
    """(16*16, 17*16, 3) uint8: a 16x16 grid of window cells plus a plain column."""
    n, px = ATLAS_WINDOWS, CELL_PX
    img = np.full((n * px, (n + 1) * px, 3), 235, dtype=np.uint8)
    for c in range(n):
        for r in range(n):
            x0, y0 = c * px + 4, r * px + 3
            img[y0 : y0 + px - 6, x0 : x0 + px - 8] = (70, 85, 105)
            img[y0 + px - 6 : y0 + px - 5, x0 - 1 : x0 + px - 7] = (200, 200, 200)  # sill
    return img


def atlas_file() -> Path:
    """The atlas as a PNG in the temp folder, named by its content, so that every process
    (bridge, workers, tests) shares one file and a killed one leaves nothing behind."""
    global _ATLAS
    if _ATLAS is None:
        from PIL import Image

        png = io.BytesIO()
        Image.fromarray(atlas_image()).save(png, format="PNG")
        data = png.getvalue()
        path = (
            Path(tempfile.gettempdir())
            / f"cosfly_facade_atlas_{hashlib.sha256(data).hexdigest()[:16]}.png"
        )
        if not path.exists() or path.read_bytes() != data:
            # Written beside its final name and renamed, so that a reader never sees half a file.
            fd, partial = tempfile.mkstemp(prefix=path.stem, suffix=".part", dir=path.parent)
            with os.fdopen(fd, "wb") as out:
                out.write(data)
            os.replace(partial, path)
        _ATLAS = path
    return _ATLAS


class TextureCache:
    """The atlas's texture id in one PyBullet client (ids do not survive resetSimulation)."""

    def __init__(self, client: int):
        self.client = client
        self._atlas: int | None = None

    def atlas(self) -> int:
        if self._atlas is None:
            self._atlas = pb.loadTexture(str(atlas_file()), physicsClientId=self.client)
        return self._atlas


def box_shell_mesh(boxes) -> tuple[list, list, list, list]:
    """Vertices, indices, uvs, normals of the walls and roofs of boxes given as
    (offset (3,), half extents (3,)) in the body frame."""
    n = ATLAS_WINDOWS
    u_per_cell = 1.0 / (n + 1)
    v_per_cell = 1.0 / n
    roof_u = ((n + 0.25) * u_per_cell, (n + 0.75) * u_per_cell)
    verts, idx, uvs, normals = [], [], [], []

    def quad(corners, normal, us, vs):
        k = len(verts)
        verts.extend(corners)
        uvs.extend([[us[0], vs[0]], [us[1], vs[0]], [us[1], vs[1]], [us[0], vs[1]]])
        normals.extend([normal] * 4)
        idx.extend([k, k + 1, k + 2, k, k + 2, k + 3])

    for (ox, oy, oz), (hx, hy, hz) in boxes:
        x0, x1, y0, y1, z0, z1 = ox - hx, ox + hx, oy - hy, oy + hy, oz - hz, oz + hz
        rows = int(np.clip(round(2 * hz / WINDOW_PITCH_M), 1, n))
        vs = (rows * v_per_cell, 0.0)  # v runs down the image: the bottom edge gets v=rows
        for (a, b), normal, width in (
            (((x0, y0), (x1, y0)), (0, -1, 0), 2 * hx),
            (((x1, y0), (x1, y1)), (1, 0, 0), 2 * hy),
            (((x1, y1), (x0, y1)), (0, 1, 0), 2 * hx),
            (((x0, y1), (x0, y0)), (-1, 0, 0), 2 * hy),
        ):
            cols = int(np.clip(round(width / WINDOW_PITCH_M), 1, n))
            corners = [[a[0], a[1], z0], [b[0], b[1], z0], [b[0], b[1], z1], [a[0], a[1], z1]]
            quad(corners, list(normal), (0.0, cols * u_per_cell), vs)
        quad(
            [[x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]],
            [0, 0, 1],
            roof_u,
            (0.25 * v_per_cell, 0.75 * v_per_cell),
        )
    return verts, idx, uvs, normals


# PyBullet's createVisualShape keeps a reference to the mesh lists it is given, so they are
# never freed (about 1.6 MB per downtown map build, measured with tracemalloc). The lists of
# each mesh are therefore built once per process and handed over again when the same map is
# rebuilt: what stays alive is bounded by the number of distinct maps, not of episodes.
_MESH_LISTS: dict[tuple, tuple] = {}


def mesh_lists(key: tuple, build) -> tuple:
    """``build()``'s mesh lists for ``key``, built once per process (see above)."""
    lists = _MESH_LISTS.get(key)
    if lists is None:
        lists = _MESH_LISTS[key] = build()
    return lists


def building_visual(boxes, rgba, client: int) -> int:
    def build():
        verts, idx, uvs, normals = box_shell_mesh(boxes)
        return [[float(v) for v in p] for p in verts], idx, uvs, normals

    key = ("building", tuple(tuple(float(v) for v in np.ravel(part)) for part in boxes))
    vertices, indices, uvs, normals = mesh_lists(key, build)
    return pb.createVisualShape(
        pb.GEOM_MESH,
        vertices=vertices,
        indices=indices,
        uvs=uvs,
        normals=normals,
        rgbaColor=list(rgba),
        physicsClientId=client,
    )
