"""Where a walking target will be, from its past and the map only: its most likely walk on
the sidewalk graph.

Targets walk the sidewalk graph (world/routes.py): along a block side to its corner, and
there, without U-turns, on around the same block, or over a zebra crossing with the
target's crossing probability (the suites draw it from 0.2-0.6; the forecast takes the
mean). So a target seen at ``xy`` walking with velocity ``vel`` is on the edge it is
walking along, and at each corner the likeliest branch is known before it turns: a lone around-the-block turn (0.6 against the crossings' 0.4) when it
walks a block side, and the straight crossing when it arrives over one. A constant
velocity forecast instead walks straight through the building at every corner, which is
where the target is hidden and the follower loses it.

Causal: nothing here reads the target's route; the graph is the static map.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .world.routes import TARGET_CROSSING_PROB, Node, SidewalkGraph, branch_probabilities

MIN_SPEED = 0.2  # m/s: slower than this the target stands (a stop) and stays put
MAX_OFF_EDGE_M = 3.0  # farther than this from every walking line: not on the graph


class SidewalkForecast:
    def __init__(
        self,
        graph: SidewalkGraph,
        crossing_prob: float = sum(TARGET_CROSSING_PROB) / 2,
        length_m: float = 200.0,
    ) -> None:
        self.graph = graph
        self.crossing_prob = crossing_prob
        self.length_m = length_m
        self.edges: list[tuple[Node, Node]] = [
            (n, m) for n, nbrs in graph.neighbours.items() for m in nbrs
        ]
        self._a = np.array([graph.points[n] for n, _ in self.edges], np.float64).reshape(-1, 2)
        self._b = np.array([graph.points[m] for _, m in self.edges], np.float64).reshape(-1, 2)

    def branches(self, prev: Node, node: Node) -> dict[Node, float]:
        """The next nodes after walking ``prev`` -> ``node`` and their probabilities, as
        the route sampler draws them (no U-turn; empty at a dead end)."""
        return branch_probabilities(self.graph, prev, node, self.crossing_prob)

    def branch(self, prev: Node, node: Node) -> Node | None:
        """The likeliest next node after walking ``prev`` -> ``node`` (ties: the
        straightest); None at a dead end."""
        prob = self.branches(prev, node)
        if not prob:
            return None
        heading = self._unit(np.subtract(self.graph.points[node], self.graph.points[prev]))

        def rank(n: Node) -> tuple[float, float]:
            turn = self._unit(np.subtract(self.graph.points[n], self.graph.points[node])) @ heading
            return round(prob[n], 9), float(turn)

        return max(prob, key=rank)

    def _edge(self, xy: np.ndarray, vel: np.ndarray) -> int | None:
        """The walking line's edge the target walks along, or None (standing, off it)."""
        speed = float(np.hypot(*vel))
        if speed < MIN_SPEED or not self.edges:
            return None
        heading = np.asarray(vel, np.float64) / speed
        ab = self._b - self._a
        seg = np.maximum(np.linalg.norm(ab, axis=1), 1e-9)
        along = ab / seg[:, None]
        s = np.clip(((xy - self._a) * along).sum(axis=1), 0.0, seg)
        dist = np.linalg.norm(self._a + along * s[:, None] - xy, axis=1)
        best = int(np.argmin(dist + 3.0 * (1.0 - along @ heading)))  # near, and walked that way
        if dist[best] > MAX_OFF_EDGE_M or along[best] @ heading < 0.5:
            return None
        return best

    def _extend(self, points: list[np.ndarray], prev: Node, node: Node) -> np.ndarray:
        """``points`` walked on from ``node`` with the likeliest branches to ``length_m``."""
        walked = float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)))
        while walked < self.length_m:
            nxt = self.branch(prev, node)
            if nxt is None:
                break
            p = np.asarray(self.graph.points[nxt], np.float64)
            walked += float(np.linalg.norm(p - points[-1]))
            points.append(p)
            prev, node = node, nxt
        return np.array(points)

    def walks(
        self, xy: np.ndarray, vel: np.ndarray, corners: int
    ) -> list[tuple[float, np.ndarray]]:
        """(probability, (M, 2) walk) for every way through the next ``corners`` corners,
        each walked on with the likeliest branches after; [] where ``walk`` is None."""
        best = self._edge(xy, vel)
        if best is None:
            return []
        prev, node = self.edges[best]
        todo = [(1.0, [np.asarray(xy, np.float64), self._b[best]], prev, node, corners)]
        done = []
        while todo:
            p, points, prev, node, left = todo.pop()
            prob = self.branches(prev, node) if left > 0 else {}
            if not prob:
                done.append((p, self._extend(points, prev, node)))
                continue
            for nxt, q in prob.items():
                q_points = [*points, np.asarray(self.graph.points[nxt], np.float64)]
                todo.append((p * q, q_points, node, nxt, left - 1))
        return done

    def walk(self, xy: np.ndarray, vel: np.ndarray) -> np.ndarray | None:
        """(M, 2) the likeliest walk ahead from ``xy`` (2,) at ``vel`` (2,), ``length_m``
        long; None where the target stands or is off every walking line."""
        best = self._edge(xy, vel)
        if best is None:
            return None
        prev, node = self.edges[best]
        return self._extend([np.asarray(xy, np.float64), self._b[best]], prev, node)

    def track(self, xy: np.ndarray, vel: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
        """A function from seconds ahead (T,) to where the target will be then (T, 2):
        along its likeliest walk at its present speed, or at constant velocity off the
        graph (standing still when it stands)."""
        xy, vel = np.asarray(xy, np.float64), np.asarray(vel, np.float64)
        speed = float(np.hypot(*vel))
        path = self.walk(xy, vel)
        if path is None:
            step = vel if speed >= MIN_SPEED else np.zeros(2)
            return lambda dt: xy[None, :] + step[None, :] * np.asarray(dt, np.float64)[:, None]
        return lambda dt: polyline_points(path, speed * np.asarray(dt, np.float64))

    @staticmethod
    def _unit(v: np.ndarray) -> np.ndarray:
        return v / max(float(np.linalg.norm(v)), 1e-9)


def polyline_points(points: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(T, 2) the points at arc lengths ``s`` (T,) along ``points`` (M, 2), held at its end."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.clip(np.asarray(s, np.float64), 0.0, cum[-1])
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    frac = (s - cum[k]) / np.maximum(seg[k], 1e-9)
    return points[k] + np.clip(frac, 0.0, 1.0)[:, None] * (points[k + 1] - points[k])
