"""Procedural city layout, pure numpy: blocks, roads, sidewalks, buildings and street props.

``generate_layout(family, seed)`` is deterministic in (family, seed). The layout is a plain
description (props made of box/cylinder/sphere parts); ``world.scene`` turns it into
PyBullet bodies. Coordinates: map frame, ENU, metres, ground at z=0.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, field

import numpy as np

from .families import FamilyParams, family_params


@dataclass
class Part:
    """One primitive of a prop, placed relative to the prop origin (prop yaw applies)."""

    # "box" (size = half extents), "cylinder" (radius, length), "sphere" (radius,), or
    # "quad": a flat upward-facing rectangle (half x, half y), ground tiles only.
    shape: str
    size: tuple[float, ...]
    offset: tuple[float, float, float]
    rgba: tuple[float, float, float, float]


@dataclass
class Prop:
    kind: str  # building, tree, pole, banner, bus_shelter, vehicle, ground
    name: str
    position: tuple[float, float, float]
    yaw: float
    parts: list[Part]
    collide: bool = True


@dataclass
class Block:
    """One city block, sidewalk included: [x0, x1] x [y0, y1]."""

    index: tuple[int, int]
    x0: float
    x1: float
    y0: float
    y1: float


@dataclass
class CityLayout:
    family: str
    seed: int
    params: FamilyParams
    blocks: dict[tuple[int, int], Block]
    bounds: tuple[float, float, float, float]  # xmin, xmax, ymin, ymax of the ground
    props: list[Prop] = field(default_factory=list)
    walk_offset: float = 0.0  # walking line distance from the block edge (m)
    road_x: tuple[float, ...] = ()  # centre lines of the roads running along y
    road_y: tuple[float, ...] = ()  # centre lines of the roads running along x
    # The low-rise street sides of each block (edge numbers: south 0, east 1, north 2,
    # west 3), in a family with low_side_prob; empty otherwise.
    low_sides: dict[tuple[int, int], frozenset[int]] = field(default_factory=dict)

    def collidable(self) -> list[Prop]:
        return [p for p in self.props if p.collide]


def layout_seed(family: str, seed: int) -> int:
    """A stable 32-bit seed for (family, seed); Python's hash() is salted, crc32 is not."""
    return zlib.crc32(f"{family}:{seed}".encode()) & 0xFFFFFFFF


GREENS = ((0.22, 0.45, 0.20), (0.30, 0.52, 0.22), (0.18, 0.38, 0.18), (0.35, 0.50, 0.25))
CAR_COLOURS = (
    (0.75, 0.10, 0.10),
    (0.10, 0.20, 0.55),
    (0.85, 0.85, 0.85),
    (0.12, 0.12, 0.12),
    (0.55, 0.55, 0.58),
    (0.85, 0.70, 0.15),
    (0.20, 0.40, 0.30),
)
ROAD = (0.30, 0.30, 0.32, 1.0)
SIDEWALK = (0.66, 0.64, 0.60, 1.0)
GRASS = (0.34, 0.50, 0.28, 1.0)
PLAZA = (0.58, 0.55, 0.50, 1.0)
MARKING = (0.92, 0.92, 0.88, 1.0)


def _rgba(c: tuple[float, float, float], jitter: float, rng: np.random.Generator):
    r, g, b = (float(np.clip(v + rng.uniform(-jitter, jitter), 0, 1)) for v in c)
    return (r, g, b, 1.0)


def generate_layout(family: str, seed: int) -> CityLayout:
    params = family_params(family, seed)
    rng = np.random.default_rng(layout_seed(family, seed))
    nx, ny = params.blocks
    widths = rng.uniform(*params.block_size, size=nx)
    heights = rng.uniform(*params.block_size, size=ny)
    road = params.road_width
    total_x = widths.sum() + road * (nx + 1)
    total_y = heights.sum() + road * (ny + 1)
    xs = -total_x / 2 + road + np.concatenate([[0.0], np.cumsum(widths + road)[:-1]])
    ys = -total_y / 2 + road + np.concatenate([[0.0], np.cumsum(heights + road)[:-1]])
    blocks = {
        (i, j): Block(
            (i, j), float(xs[i]), float(xs[i] + widths[i]), float(ys[j]), float(ys[j] + heights[j])
        )
        for i in range(nx)
        for j in range(ny)
    }
    margin = 30.0
    bounds = (
        -total_x / 2 - margin,
        total_x / 2 + margin,
        -total_y / 2 - margin,
        total_y / 2 + margin,
    )
    road_x = (float(xs[0] - road / 2), *(float(xs[i] + widths[i] + road / 2) for i in range(nx)))
    road_y = (float(ys[0] - road / 2), *(float(ys[j] + heights[j] + road / 2) for j in range(ny)))
    layout = CityLayout(
        family,
        seed,
        params,
        blocks,
        bounds,
        walk_offset=params.sidewalk_width * 0.6,
        road_x=road_x,
        road_y=road_y,
    )
    builder = _Builder(layout, rng)
    builder.buildings()
    builder.street_props()
    builder.banners()
    builder.ground(xs, ys, widths, heights)
    return layout


class _Builder:
    def __init__(self, layout: CityLayout, rng: np.random.Generator):
        self.layout = layout
        self.p = layout.params
        self.rng = rng
        self.counts: dict[str, int] = {}

    def add(self, kind: str, position, yaw: float, parts: list[Part], collide: bool = True):
        n = self.counts.get(kind, 0)
        self.counts[kind] = n + 1
        pos = tuple(float(v) for v in position)
        self.layout.props.append(Prop(kind, f"{kind}_{n}", pos, float(yaw), parts, collide))

    # --- buildings and yards -------------------------------------------------------------
    def buildings(self):
        p, rng = self.p, self.rng
        sw = p.sidewalk_width
        for block in self.layout.blocks.values():
            low = self._low_sides(block)
            ix0, ix1, iy0, iy1 = block.x0 + sw, block.x1 - sw, block.y0 + sw, block.y1 - sw
            regions = [(ix0, ix1, iy0, iy1)]
            if rng.random() < p.alley_prob:  # a narrow alley splits the block in two
                alley = rng.uniform(2.5, 4.0)
                if rng.random() < 0.5:
                    mid = rng.uniform(ix0 + 0.4 * (ix1 - ix0), ix0 + 0.6 * (ix1 - ix0))
                    regions = [(ix0, mid - alley / 2, iy0, iy1), (mid + alley / 2, ix1, iy0, iy1)]
                else:
                    mid = rng.uniform(iy0 + 0.4 * (iy1 - iy0), iy0 + 0.6 * (iy1 - iy0))
                    regions = [(ix0, ix1, iy0, mid - alley / 2), (ix0, ix1, mid + alley / 2, iy1)]
            for rx0, rx1, ry0, ry1 in regions:
                self._lots(rx0, rx1, ry0, ry1, low)

    def _low_sides(self, block: Block) -> frozenset[int]:
        """The block's low-rise street sides (edge numbers of ``_edge_frame``); none, and no
        draw, in a family without them."""
        if self.p.low_side_prob <= 0:
            return frozenset()
        draws = self.rng.random(4)
        low = frozenset(int(e) for e in np.flatnonzero(draws < self.p.low_side_prob))
        self.layout.low_sides[block.index] = low
        return low

    def _lots(self, x0, x1, y0, y1, low: frozenset[int] = frozenset()):
        p, rng = self.p, self.rng
        nlx = int(rng.integers(p.lots[0], p.lots[1] + 1))
        nly = int(rng.integers(p.lots[0], p.lots[1] + 1))
        cuts_x = np.sort(rng.uniform(0.25, 0.75, nlx - 1)) if nlx > 1 else np.array([])
        cuts_y = np.sort(rng.uniform(0.25, 0.75, nly - 1)) if nly > 1 else np.array([])
        ex = np.concatenate([[x0], x0 + cuts_x * (x1 - x0), [x1]])
        ey = np.concatenate([[y0], y0 + cuts_y * (y1 - y0), [y1]])
        for a in range(nlx):
            for b in range(nly):
                lx0, lx1, ly0, ly1 = ex[a], ex[a + 1], ey[b], ey[b + 1]
                # A lot on a low-rise side (south 0, east 1, north 2, west 3) is low.
                sides = {0: b == 0, 1: a == nlx - 1, 2: b == nly - 1, 3: a == 0}
                is_low = any(sides[e] for e in low)
                fill = p.low_fill if is_low else p.building_fill
                lo, hi = p.low_height if is_low else p.building_height
                if rng.random() < fill:
                    # Setback on the street-facing sides, a small gap to the neighbours.
                    sb = rng.uniform(*(p.low_setback if is_low else p.setback), size=4)
                    gap = rng.uniform(0.3, 1.5)
                    bx0 = lx0 + (sb[0] if a == 0 else gap)
                    bx1 = lx1 - (sb[1] if a == nlx - 1 else gap)
                    by0 = ly0 + (sb[2] if b == 0 else gap)
                    by1 = ly1 - (sb[3] if b == nly - 1 else gap)
                    if bx1 - bx0 < 3 or by1 - by0 < 3:
                        continue
                    h = float(lo * (hi / lo) ** rng.random())  # log-uniform: many low, few towers
                    colour = _rgba(p.palette[int(rng.integers(len(p.palette)))], 0.05, rng)
                    hx, hy = (bx1 - bx0) / 2, (by1 - by0) / 2
                    parts = [Part("box", (hx, hy, h / 2), (0, 0, h / 2), colour)]
                    if h < 12 and rng.random() < 0.6:  # a darker roof slab on low houses
                        roof = _rgba((0.45, 0.25, 0.20), 0.05, rng)
                        parts.append(Part("box", (hx * 0.9, hy * 0.9, 0.4), (0, 0, h + 0.4), roof))
                    elif h >= 12 and rng.random() < 0.5:  # a rooftop structure on towers
                        parts.append(
                            Part("box", (hx * 0.4, hy * 0.4, 1.5), (0, 0, h + 1.5), colour)
                        )
                    self.add("building", ((bx0 + bx1) / 2, (by0 + by1) / 2, 0.0), 0.0, parts)
                else:
                    for _ in range(p.yard_trees):
                        if lx1 - lx0 < 6 or ly1 - ly0 < 6:
                            break
                        tx = rng.uniform(lx0 + 3, lx1 - 3)
                        ty = rng.uniform(ly0 + 3, ly1 - 3)
                        self.tree(tx, ty, big=True)

    def tree(
        self,
        x: float,
        y: float,
        big: bool = False,
        yaw_along: float = 0.0,
        radius_range: tuple[float, float] | None = None,
    ):
        rng = self.rng
        trunk_h = rng.uniform(2.6, 3.6) * (1.3 if big else 1.0)
        # Street trees stay narrow enough that the walking line is mostly outside the
        # canopy; yard trees may be big.
        street = radius_range or self.p.street_tree_radius
        radius = rng.uniform(2.2, 3.2) if big else rng.uniform(*street)
        green = _rgba(GREENS[int(rng.integers(len(GREENS)))], 0.04, rng)
        parts = [
            Part("cylinder", (0.18, trunk_h), (0, 0, trunk_h / 2), (0.36, 0.26, 0.18, 1.0)),
            Part("sphere", (radius,), (0, 0, trunk_h + radius * 0.7), green),
        ]
        if rng.random() < 0.5:  # a second, offset canopy lobe: less of a lollipop
            r2 = radius * 0.7
            parts.append(Part("sphere", (r2,), (radius * 0.4, 0, trunk_h + radius * 1.2), green))
        yaw = float(rng.uniform(0, 2 * math.pi)) if big else yaw_along
        self.add("tree", (x, y, 0.0), yaw, parts)

    # --- street furniture along every block edge -----------------------------------------
    def street_props(self):
        p, rng = self.p, self.rng
        for block in self.layout.blocks.values():
            shelters = int(rng.poisson(p.shelters_per_block))
            shelter_edges = set(rng.choice(4, size=min(shelters, 4), replace=False).tolist())
            low = self.layout.low_sides.get(block.index, frozenset())
            for edge in range(4):
                start, direction, outward, length = _edge_frame(block, edge)
                self._edge(start, direction, outward, length, edge in shelter_edges, edge in low)

    def _edge(self, start, direction, outward, length, shelter: bool, low: bool = False):
        p, rng = self.p, self.rng
        spacing = p.low_tree_spacing if low else p.street_tree_spacing
        tree_prob = p.low_tree_prob if low else p.tree_prob
        radius = p.low_tree_radius if low else p.street_tree_radius
        kerb = 0.8  # props stand this far inside the kerb
        yaw = math.atan2(direction[1], direction[0])
        taken: list[tuple[float, float]] = []  # (along, half-length) intervals on the edge

        def free(s: float, half: float) -> bool:
            return all(abs(s - t) > half + h + 0.5 for t, h in taken)

        def at(s: float, inset: float):
            return start + direction * s - outward * inset

        if shelter and length > 20:
            s = rng.uniform(8, length - 8)
            depth = min(1.6, p.sidewalk_width * 0.4)
            self._shelter(at(s, kerb + depth / 2 - 0.3), yaw, depth)
            taken.append((s, 2.5))
        if p.pole_spacing > 0:
            s = rng.uniform(3, p.pole_spacing)
            while s < length - 3:
                if free(s, 0.3):
                    self._pole(at(s, kerb - 0.3), yaw)
                    taken.append((s, 0.3))
                s += p.pole_spacing
        if spacing > 0:
            s = rng.uniform(4, 4 + spacing / 2)
            while s < length - 4:
                if rng.random() < tree_prob and free(s, 1.0):
                    inset = rng.uniform(*p.low_tree_inset) if low else kerb - 0.2
                    x, y = at(s, inset)
                    # The lobe leans along the kerb, not over the walking line.
                    lean = yaw + (math.pi if rng.random() < 0.5 else 0.0)
                    self.tree(x, y, yaw_along=lean, radius_range=radius)
                    taken.append((s, 1.0))
                s += spacing * rng.uniform(0.8, 1.2)
        # Parked vehicles stand in the road, beside the kerb, away from the corners.
        n = int(rng.poisson(p.parked_per_edge))
        spots: list[float] = []
        for _ in range(n):
            s = rng.uniform(10, max(10.5, length - 10))
            if all(abs(s - t) > 5.5 for t in spots):
                spots.append(s)
                self._vehicle(start + direction * s + outward * 1.3, yaw)

    def _pole(self, xy, yaw: float):
        parts = [
            Part("cylinder", (0.1, 7.0), (0, 0, 3.5), (0.25, 0.26, 0.28, 1.0)),
            Part("box", (0.6, 0.08, 0.06), (0, 0, 7.0), (0.25, 0.26, 0.28, 1.0)),
        ]
        self.add("pole", (xy[0], xy[1], 0.0), yaw + math.pi / 2, parts)

    def _shelter(self, xy, yaw: float, depth: float):
        glass = (0.55, 0.65, 0.72, 1.0)
        frame = (0.30, 0.32, 0.35, 1.0)
        hd = depth / 2
        parts = [
            Part("box", (2.0, hd + 0.1, 0.06), (0, 0, 2.6), frame),  # roof
            Part("box", (2.0, 0.04, 1.1), (0, -hd, 1.35), glass),  # back wall (building side)
            Part("box", (0.04, hd, 1.1), (-1.96, 0, 1.35), glass),  # side walls
            Part("box", (0.04, hd, 1.1), (1.96, 0, 1.35), glass),
            Part("box", (1.6, 0.2, 0.25), (0, -hd + 0.3, 0.45), frame),  # bench
        ]
        self.add("bus_shelter", (xy[0], xy[1], 0.0), yaw, parts)

    def _vehicle(self, xy, yaw: float):
        rng = self.rng
        colour = _rgba(CAR_COLOURS[int(rng.integers(len(CAR_COLOURS)))], 0.03, rng)
        if rng.random() < 0.15:  # a van
            parts = [
                Part("box", (2.6, 1.0, 1.1), (0, 0, 1.4), colour),
                Part("box", (2.6, 0.95, 0.15), (0, 0, 0.3), (0.08, 0.08, 0.08, 1.0)),
            ]
        else:
            parts = [
                Part("box", (2.2, 0.9, 0.4), (0, 0, 0.7), colour),
                Part("box", (1.2, 0.82, 0.35), (-0.2, 0, 1.45), (0.20, 0.24, 0.30, 1.0)),
                Part("box", (2.1, 0.85, 0.15), (0, 0, 0.3), (0.08, 0.08, 0.08, 1.0)),
            ]
        self.add("vehicle", (xy[0], xy[1], 0.0), yaw, parts)

    # --- banners strung across roads -----------------------------------------------------
    def banners(self):
        p, rng = self.p, self.rng
        nx, ny = p.blocks
        blocks = self.layout.blocks
        road = p.road_width
        banner_colours = (
            (0.80, 0.15, 0.15),
            (0.95, 0.75, 0.10),
            (0.15, 0.35, 0.75),
            (0.90, 0.45, 0.10),
        )
        for i in range(nx - 1):
            for j in range(ny):
                if rng.random() < p.banner_prob:
                    b = blocks[(i, j)]
                    y = rng.uniform(b.y0 + 6, b.y1 - 6)
                    self._banner((b.x1 + road / 2, y), 0.0, road, rng, banner_colours)
        for i in range(nx):
            for j in range(ny - 1):
                if rng.random() < p.banner_prob:
                    b = blocks[(i, j)]
                    x = rng.uniform(b.x0 + 6, b.x1 - 6)
                    self._banner((x, b.y1 + road / 2), math.pi / 2, road, rng, banner_colours)

    def _banner(self, centre, yaw, road, rng, colours):
        # The banner spans the road along the local x axis, between two sidewalk poles.
        span = road + 2 * 0.9
        height = rng.uniform(5.0, 6.5)
        colour = _rgba(colours[int(rng.integers(len(colours)))], 0.05, rng)
        cloth = [Part("box", (road / 2 - 0.3, 0.03, 0.6), (0, 0, height), colour)]
        self.add("banner", (centre[0], centre[1], 0.0), yaw, cloth)
        c, s = math.cos(yaw), math.sin(yaw)
        for side in (-1, 1):
            px, py = centre[0] + side * span / 2 * c, centre[1] + side * span / 2 * s
            pole = [
                Part(
                    "cylinder",
                    (0.08, height + 0.8),
                    (0, 0, (height + 0.8) / 2),
                    (0.3, 0.3, 0.3, 1.0),
                )
            ]
            self.add("pole", (px, py, 0.0), yaw, pole)

    # --- ground: non-overlapping tiles (TinyRenderer cost grows with overdraw) -----------
    def ground(self, xs, ys, widths, heights):
        p = self.p
        xmin, xmax, ymin, ymax = self.layout.bounds

        def tile(kind, x0, x1, y0, y1, rgba):
            hx, hy = (x1 - x0) / 2, (y1 - y0) / 2
            if hx <= 0 or hy <= 0:
                return
            part = Part("quad", (hx, hy), (0, 0, 0), rgba)
            self.add(kind, ((x0 + x1) / 2, (y0 + y1) / 2, 0.0), 0.0, [part], collide=False)

        # Roads fill everything between blocks: one big road slab, blocks drawn on top would
        # overdraw, so lay the road as strips around the blocks instead.
        road = p.road_width
        gx0, gx1 = xs[0] - road, xs[-1] + widths[-1] + road
        gy0, gy1 = ys[0] - road, ys[-1] + heights[-1] + road
        for i in range(len(xs) + 1):  # vertical road strips, full length
            x0 = gx0 if i == 0 else xs[i - 1] + widths[i - 1]
            tile("road", x0, x0 + road, gy0, gy1, ROAD)
        for i in range(len(xs)):
            for j in range(len(ys) + 1):  # horizontal strips between the vertical ones
                y0 = gy0 if j == 0 else ys[j - 1] + heights[j - 1]
                tile("road", xs[i], xs[i] + widths[i], y0, y0 + road, ROAD)
        # Grass margin around the city.
        tile("ground", xmin, xmax, ymin, gy0, GRASS)
        tile("ground", xmin, xmax, gy1, ymax, GRASS)
        tile("ground", xmin, gx0, gy0, gy1, GRASS)
        tile("ground", gx1, xmax, gy0, gy1, GRASS)
        sw = p.sidewalk_width
        for block in self.layout.blocks.values():
            x0, x1, y0, y1 = block.x0, block.x1, block.y0, block.y1
            tile("sidewalk", x0, x1, y0, y0 + sw, SIDEWALK)
            tile("sidewalk", x0, x1, y1 - sw, y1, SIDEWALK)
            tile("sidewalk", x0, x0 + sw, y0 + sw, y1 - sw, SIDEWALK)
            tile("sidewalk", x1 - sw, x1, y0 + sw, y1 - sw, SIDEWALK)
            inner = GRASS if p.building_fill < 0.8 else PLAZA
            tile("ground", x0 + sw, x1 - sw, y0 + sw, y1 - sw, inner)
        # Zebra crossings where the walking lines cross the roads: one prop per crossing.
        w = self.layout.walk_offset
        stripes = max(2, int(road / 2.0))
        for (i, j), b in self.layout.blocks.items():
            if (i + 1, j) in self.layout.blocks:
                for y in (b.y0 + w, b.y1 - w):
                    parts = [
                        Part("quad", (0.25, 1.4), (0.75 + 2.0 * k - road / 2, 0, 0.02), MARKING)
                        for k in range(stripes)
                    ]
                    self.add("marking", (b.x1 + road / 2, y, 0.0), 0.0, parts, collide=False)
            if (i, j + 1) in self.layout.blocks:
                for x in (b.x0 + w, b.x1 - w):
                    parts = [
                        Part("quad", (1.4, 0.25), (0, 0.75 + 2.0 * k - road / 2, 0.02), MARKING)
                        for k in range(stripes)
                    ]
                    self.add("marking", (x, b.y1 + road / 2, 0.0), 0.0, parts, collide=False)


def _edge_frame(block: Block, edge: int):
    """Start point, unit direction, outward normal and length of one block edge (road side)."""
    x0, x1, y0, y1 = block.x0, block.x1, block.y0, block.y1
    if edge == 0:  # south
        return np.array([x0, y0]), np.array([1.0, 0.0]), np.array([0.0, -1.0]), x1 - x0
    if edge == 1:  # east
        return np.array([x1, y0]), np.array([0.0, 1.0]), np.array([1.0, 0.0]), y1 - y0
    if edge == 2:  # north
        return np.array([x1, y1]), np.array([-1.0, 0.0]), np.array([0.0, 1.0]), x1 - x0
    return np.array([x0, y1]), np.array([0.0, -1.0]), np.array([-1.0, 0.0]), y1 - y0
