"""Sidewalk graph, route sampling and walking along a route.

Walking lines run around every block at ``layout.walk_offset`` from the kerb; zebra
crossings join the corners of neighbouring blocks. A route is a polyline on this graph.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .layout import CityLayout

Node = tuple[int, int, int]  # block i, block j, corner 0..3 (SW, SE, NE, NW)

# The suites draw each target's crossing probability from this range (generation.py).
TARGET_CROSSING_PROB = (0.2, 0.6)


@dataclass
class SidewalkGraph:
    points: dict[Node, tuple[float, float]]
    neighbours: dict[Node, list[Node]]

    def crossing(self, a: Node, b: Node) -> bool:
        return a[:2] != b[:2]


def sidewalk_graph(layout: CityLayout) -> SidewalkGraph:
    w = layout.walk_offset
    points: dict[Node, tuple[float, float]] = {}
    neighbours: dict[Node, list[Node]] = {}
    for (i, j), b in layout.blocks.items():
        corners = [
            (b.x0 + w, b.y0 + w),
            (b.x1 - w, b.y0 + w),
            (b.x1 - w, b.y1 - w),
            (b.x0 + w, b.y1 - w),
        ]
        for c, xy in enumerate(corners):
            points[(i, j, c)] = xy
            neighbours[(i, j, c)] = [(i, j, (c + 1) % 4), (i, j, (c - 1) % 4)]
    for i, j, c in list(points):
        # Crossings: east neighbour joins corners 1<->0 and 2<->3, north joins 3<->0, 2<->1.
        if (i + 1, j, 0) in points:
            for a, b in ((1, 0), (2, 3)):
                if c == a:
                    neighbours[(i, j, a)].append((i + 1, j, b))
                    neighbours[(i + 1, j, b)].append((i, j, a))
        if (i, j + 1, 0) in points:
            for a, b in ((3, 0), (2, 1)):
                if c == a:
                    neighbours[(i, j, a)].append((i, j + 1, b))
                    neighbours[(i, j + 1, b)].append((i, j, a))
    return SidewalkGraph(points, neighbours)


def next_options(graph: SidewalkGraph, prev: Node, cur: Node) -> tuple[list[Node], list[Node]]:
    """(crossings, along): where a walker at ``cur`` coming from ``prev`` may go next, no
    U-turns; ``along`` (around the block) is every option where a corner has no ring
    neighbour left."""
    options = [n for n in graph.neighbours[cur] if n != prev]
    crossings = [n for n in options if graph.crossing(cur, n)]
    along = [n for n in options if not graph.crossing(cur, n)]
    return crossings, along or options


def branch_probabilities(
    graph: SidewalkGraph, prev: Node, cur: Node, crossing_prob: float
) -> dict[Node, float]:
    """Each next node's probability under ``sample_route``'s draw (empty at a dead end)."""
    crossings, along = next_options(graph, prev, cur)
    p_along = 1.0 - crossing_prob if crossings else 1.0
    prob = {n: p_along / len(along) for n in along}
    for n in crossings:
        prob[n] = prob.get(n, 0.0) + crossing_prob / len(crossings)
    return prob


def sample_route(
    graph: SidewalkGraph,
    rng: np.random.Generator,
    length: float,
    crossing_prob: float = 0.35,
    start: Node | None = None,
    inner_bias: tuple[int, int] | None = None,
) -> list[tuple[float, float]]:
    """A random walk on the sidewalk graph at least ``length`` m long, no U-turns.

    The walk starts part-way along a block side; ``inner_bias`` (blocks nx, ny) keeps the
    start off the outermost blocks so the route stays inside the city.
    """
    nodes = sorted(graph.points)
    if start is None:
        if inner_bias is not None:
            nx, ny = inner_bias
            inner = [n for n in nodes if 0 < n[0] < nx - 1 and 0 < n[1] < ny - 1]
            nodes = inner or nodes
        start = nodes[int(rng.integers(len(nodes)))]
    prev = start
    ring = [n for n in graph.neighbours[start] if not graph.crossing(start, n)]
    cur = ring[int(rng.integers(len(ring)))]
    a, b = np.array(graph.points[prev]), np.array(graph.points[cur])
    first = a + (b - a) * rng.uniform(0.1, 0.6)
    route = [tuple(first.tolist()), graph.points[cur]]
    total = float(np.linalg.norm(b - first))
    while total < length:
        crossings, along = next_options(graph, prev, cur)
        pool = crossings if crossings and rng.random() < crossing_prob else along
        nxt = pool[int(rng.integers(len(pool)))]
        total += math.dist(graph.points[cur], graph.points[nxt])
        route.append(graph.points[nxt])
        prev, cur = cur, nxt
    return [(float(x), float(y)) for x, y in route]


class RouteWalker:
    """Where a pedestrian is at time t: constant speed along the polyline with stops.

    ``stops`` are (arc-length m, duration s); the walker stands still there. Past the end of
    the route it stands at the last point.
    """

    def __init__(self, route, speed: float, stops=(), t0: float = 0.0):
        pts = np.asarray(route, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[0] < 2 or pts.shape[1] != 2:
            raise ValueError("route needs at least two (x, y) points")
        self.points = pts
        seg = np.diff(pts, axis=0)
        self.seg_len = np.linalg.norm(seg, axis=1)
        self.cum = np.concatenate([[0.0], np.cumsum(self.seg_len)])
        self.length = float(self.cum[-1])
        self.speed = float(speed)
        self.stops = sorted((float(s), float(d)) for s, d in stops)
        self.t0 = t0

    def arc_length(self, t: float) -> tuple[float, bool]:
        """Arc length walked at time t and whether the walker stands still then."""
        t = max(0.0, t - self.t0)
        s_prev, t_used = 0.0, 0.0
        for s_stop, dur in self.stops:
            t_reach = t_used + (s_stop - s_prev) / self.speed
            if t < t_reach:
                break
            if t < t_reach + dur:
                return min(s_stop, self.length), True
            t_used, s_prev = t_reach + dur, s_stop
        s = s_prev + (t - t_used) * self.speed
        if s >= self.length:
            return self.length, True
        return s, False

    def point_at(self, s: float) -> np.ndarray:
        """(2,) point at arc length s; before the start it extends the first segment back."""
        if s <= 0:
            d = self.points[1] - self.points[0]
            return self.points[0] + d / max(self.seg_len[0], 1e-9) * s
        s = min(s, self.length)
        k = int(np.clip(np.searchsorted(self.cum, s, side="right") - 1, 0, len(self.seg_len) - 1))
        u = (s - self.cum[k]) / max(self.seg_len[k], 1e-9)
        return self.points[k] + (self.points[k + 1] - self.points[k]) * min(max(u, 0.0), 1.0)

    def pose(self, t: float) -> tuple[float, float, float, float, bool]:
        """(x, y, yaw, arc_length, standing) at time t."""
        s, standing = self.arc_length(t)
        k = int(np.clip(np.searchsorted(self.cum, s, side="right") - 1, 0, len(self.seg_len) - 1))
        while self.seg_len[k] <= 1e-9 and k > 0:
            k -= 1
        u = (s - self.cum[k]) / max(self.seg_len[k], 1e-9)
        a, b = self.points[k], self.points[k + 1]
        xy = a + (b - a) * min(max(u, 0.0), 1.0)
        yaw = math.atan2(b[1] - a[1], b[0] - a[0])
        return float(xy[0]), float(xy[1]), yaw, s, standing
