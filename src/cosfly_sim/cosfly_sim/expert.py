"""The privileged, visibility-aware expert planner.

Privileged: it knows the target's whole future (its route, speed and stops) and the map.
At the first call of an episode it computes, by dynamic programming backwards in time, a
cost-to-go V_k over a lattice of candidate UAV positions around the target at every
decision time (rings around the target at 17-32 m every 10 degrees, plus points on the
road centre lines, which is where a follower fits in narrow streets; altitude levels one
vertical step apart). A node's cost is

- line of sight: the paper's blocking rule on rays from the node to the target's centre,
  head and feet at the layer time and to its centre one second earlier;
- stand-off error |d - d*| with d* = 28 m;
- the target leaving the vertical field of view, and leaving the preferred altitude;

nodes inside the inflated obstacle map are removed, and a move between layers must stay
inside the per-step limits and clear the obstacles. V therefore prefers positions that will
keep line of sight around corners and behind occluders, not just now.

Executing from any state (on or off the lattice): candidate deltas (a grid inside the
limits plus every reachable lattice node) are flown through the vehicle's own dynamics
(``uav.simulate_steps``, momentum included); those whose whole path clears the inflated
obstacles (and leave room to stop in a following hold step) are scored by a soft look-up
of V at where they end plus a penalty for losing the target from the image, and the
best is taken. A
chunk of H_a = 8 chains this step by step. The first delta is what the receding-horizon
controller executes; the rollout is deterministic, so the expert path can be recomputed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as pb

from .camera import CameraIntrinsics
from .forecast import SidewalkForecast
from .limits import (
    ACTION_HORIZON,
    FRAME_DT,
    FRAMES_PER_STEP,
    STANDOFF_M,
    STEP_DT,
    UAV_LIMITS,
    UavLimits,
    wrap_angle,
)
from .pedestrians import HEAD_Z, HIP_Z
from .uav import simulate_steps, simulate_steps_from
from .world.routes import RouteWalker
from .world.scene import RAY_MASK, HeightMap

TARGET_Z = HIP_Z + 0.1  # height of the target's centre point
PREROLL_S = (FRAMES_PER_STEP - 1) * FRAME_DT  # the first decision is taken at frame 4


@dataclass(frozen=True)
class ExpertConfig:
    standoff: float = STANDOFF_M
    step_fraction: float = 0.95  # plan inside 95% of the per-step limits
    radii: tuple[float, ...] = (17.0, 22.0, 27.0, 32.0)  # horizontal lattice rings (m)
    bearings: int = 36
    road_spacing: float = 3.0  # m between lattice points on the road centre lines
    heights: tuple[float, ...] = (9.2, 11.0, 12.8, 14.6, 16.4)  # lattice altitudes (m)
    min_height: float = 6.0  # lowest camera height the executor uses (m)
    max_height: float = 24.0
    vertical_margin: float = 1.5  # m above the inflated obstacle tops
    w_los: float = 10.0
    w_mid: float = 3.0
    w_dist: float = 0.15  # per metre of stand-off error
    w_view: float = 0.5  # per degree outside the usable vertical field of view
    w_alt: float = 0.03  # per metre away from the preferred height
    w_move: float = 0.02  # per metre moved
    w_snap: float = 0.4  # per metre between an executed end point and a lattice node
    w_excess: float = 1.5  # per metre a lattice move exceeds the per-step limits
    view_margin_deg: float = 6.0
    extra_layers: int = ACTION_HORIZON  # lattice layers past the episode end, for chunks
    local_radii: tuple[float, ...] = (0.0, 1.25, 2.5, 3.75, 4.75)
    local_directions: int = 12
    local_dz: tuple[float, ...] = (-1.5, 0.0, 1.5)


class ExpertPlanner:
    def __init__(
        self,
        client: int,
        heightmap: HeightMap,
        target: RouteWalker,
        road_lines: tuple[tuple[float, ...], tuple[float, ...]],
        intrinsics: CameraIntrinsics,
        planned_frames: int = 180,
        limits: UavLimits = UAV_LIMITS,
        config: ExpertConfig = ExpertConfig(),
    ):
        self.client = client
        self.heightmap = heightmap
        self.target = target
        self.road_x = np.asarray(road_lines[0])
        self.road_y = np.asarray(road_lines[1])
        self.k = intrinsics
        self.limits = limits
        self.cfg = config
        self.planned_frames = planned_frames
        self.preferred_z = TARGET_Z + config.standoff * math.sin(intrinsics.pitch)
        self.trail = config.standoff * math.cos(intrinsics.pitch)
        self._offsets = self._local_offsets()
        self._lattice: list[np.ndarray] | None = None  # per layer (N_k, 3) node positions
        self._value: list[np.ndarray] | None = None  # per layer (N_k,) cost-to-go

    # --- target knowledge ----------------------------------------------------------------
    def target_xy(self, t: float) -> np.ndarray:
        x, y, _, _, _ = self.target.pose(t)
        return np.array([x, y])

    def target_motion(self, t: float, motion_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(xy (2,), velocity (2,)): where the target is at ``t`` and its mean velocity over
        the last ``motion_s`` seconds (its past only)."""
        xy = self.target_xy(t)
        return xy, (xy - self.target_xy(t - motion_s)) / motion_s

    def trail_point(self, t: float) -> np.ndarray:
        """(2,) the route point one stand-off behind the target at time t, moved across
        to the centre line of the road beside it: the freest corridor of the street."""
        s, _ = self.target.arc_length(t)
        behind = s - self.trail
        p = self.target.point_at(behind)
        d = self.target.point_at(behind + 1.0) - p
        if abs(d[0]) >= abs(d[1]):  # walking along x: the road beside runs along x
            return np.array([p[0], self.road_y[np.argmin(np.abs(self.road_y - p[1]))]])
        return np.array([self.road_x[np.argmin(np.abs(self.road_x - p[0]))], p[1]])

    @staticmethod
    def layer_time(k: int) -> float:
        """Sim time of lattice layer k: the decision time of step k (layer 0 = frame 4)."""
        return PREROLL_S + k * STEP_DT

    # --- the cost-to-go ------------------------------------------------------------------
    def rays_free(self, origins: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """(N, G) 1.0 where origin -> goal is not blocked 0.5 m before the goal.
        goals: (G, 3) shared by all origins, or (N, G, 3) per origin."""
        n = len(origins)
        if goals.ndim == 2:
            goals = np.broadcast_to(goals[None], (n, *goals.shape))
        g = goals.shape[1]
        starts = np.repeat(origins, g, axis=0)
        ends = goals.reshape(-1, 3)
        free = np.ones(n * g)
        chunk = 8000  # rayTestBatch's batch limit is larger; keep calls moderate
        for i in range(0, n * g, chunk):
            res = pb.rayTestBatch(
                starts[i : i + chunk].tolist(),
                ends[i : i + chunk].tolist(),
                collisionFilterMask=RAY_MASK,
                physicsClientId=self.client,
            )
            body = np.fromiter((r[0] for r in res), dtype=np.int64, count=len(res))
            frac = np.fromiter((r[2] for r in res), dtype=np.float64, count=len(res))
            length = np.linalg.norm(ends[i : i + chunk] - starts[i : i + chunk], axis=1)
            free[i : i + chunk] = ~((body >= 0) & (frac * length <= length - 0.5))
        return free.reshape(n, g)

    def _layer_points(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Lattice of one layer: xy points (M, 2) and which of the heights are clear (M, H)."""
        c = self.cfg
        tgt = self.target_xy(t)
        ang = np.arange(c.bearings) * (2 * math.pi / c.bearings)
        r, a = np.meshgrid(np.asarray(c.radii), ang, indexing="ij")
        ring = np.stack([tgt[0] + r * np.cos(a), tgt[1] + r * np.sin(a)], axis=-1).reshape(-1, 2)
        # Plus points on the road centre lines: in narrow streets the free corridor is too
        # thin for the rings to land in, and that is where a follower has to fly.
        lo, hi = c.radii[0], c.radii[-1]
        along = np.arange(-hi, hi + 1e-6, c.road_spacing)
        lines = [
            np.stack([np.full_like(along, rx), tgt[1] + along], axis=1)
            for rx in self.road_x
            if abs(rx - tgt[0]) <= hi
        ]
        lines += [
            np.stack([tgt[0] + along, np.full_like(along, ry)], axis=1)
            for ry in self.road_y
            if abs(ry - tgt[1]) <= hi
        ]
        if lines:
            road = np.concatenate(lines, axis=0)
            dist = np.linalg.norm(road - tgt[None, :], axis=1)
            ring = np.concatenate([ring, road[(dist >= lo - 4) & (dist <= hi)]], axis=0)
        heights = np.asarray(c.heights)
        valid = heights[None, :] > self.heightmap.clearance_top(ring)[:, None] + c.vertical_margin
        return ring, valid

    @staticmethod
    def _flatten(xy: np.ndarray, valid: np.ndarray, heights: np.ndarray) -> np.ndarray:
        """Valid nodes (N, 3), xy-major with heights inner."""
        nodes = np.concatenate(
            [np.repeat(xy, len(heights), axis=0), np.tile(heights, len(xy))[:, None]], axis=1
        )
        return nodes[valid.reshape(-1)]

    def _node_cost(self, nodes: np.ndarray, t: float) -> np.ndarray:
        c = self.cfg
        tgt = self.target_xy(t)
        prev = self.target_xy(t - 2 * FRAME_DT)
        goals = np.array(
            [
                [tgt[0], tgt[1], TARGET_Z],
                [tgt[0], tgt[1], HEAD_Z],
                [tgt[0], tgt[1], 0.12],
                [prev[0], prev[1], TARGET_Z],
            ]
        )
        free = self.rays_free(nodes, goals)
        cost = c.w_los * (1 - free[:, :3].mean(axis=1)) + c.w_mid * (1 - free[:, 3])
        return cost + self._shape_cost(nodes, tgt)

    def off_vertical_view(self, pos: np.ndarray, tgt_xy: np.ndarray) -> np.ndarray:
        """(...) degrees by which the target (its centre at ``tgt_xy`` (..., 2)) seen from
        ``pos`` (..., 3) lies outside the fixed-pitch camera's vertical field of view, less
        the view margin; 0 inside."""
        horiz = np.maximum(np.linalg.norm(tgt_xy - pos[..., :2], axis=-1), 1e-3)
        depression = np.degrees(np.arctan2(pos[..., 2] - TARGET_Z, horiz))
        half_v = math.degrees(self.k.vfov / 2) - self.cfg.view_margin_deg
        return np.maximum(0.0, np.abs(depression - math.degrees(self.k.pitch)) - half_v)

    def _shape_cost(self, pos: np.ndarray, tgt: np.ndarray) -> np.ndarray:
        """Stand-off, field-of-view and altitude terms for positions (N, 3)."""
        c = self.cfg
        rel = np.array([tgt[0], tgt[1], TARGET_Z])[None, :] - pos
        dist = np.linalg.norm(rel, axis=1)
        off_v = self.off_vertical_view(pos, tgt)
        return (
            c.w_dist * np.abs(dist - c.standoff)
            + c.w_view * off_v
            + c.w_alt * np.abs(pos[:, 2] - self.preferred_z)
        )

    def _backup(self, xy_a: np.ndarray, xy_b: np.ndarray, v_next: np.ndarray) -> np.ndarray:
        """(Ma, H) min over moves to layer b of (move cost + V_b), for every a node.

        Moves inside the per-step limits cost w_move per metre; longer ones are allowed
        with w_excess per metre over the limit, so the lattice has no dead ends where
        obstacles thin it out (the executor then lags, which V prices); moves over 1.6
        steps' reach are not considered. The straight segment must clear the inflated
        obstacles at its midpoint (both ends are clear nodes). v_next: (Mb, H), inf where
        a node is not clear. A node with no feasible move gets 1e3, so V stays usable."""
        lim, c = self.limits, self.cfg
        heights = np.asarray(c.heights)
        reach_xy = lim.max_step_xy * c.step_fraction
        reach_z = lim.max_step_z * c.step_fraction
        best = np.full((len(xy_a), len(heights)), np.inf)
        if len(xy_a) and len(xy_b):
            dx = xy_a[:, None, 0] - xy_b[None, :, 0]
            dy = xy_a[:, None, 1] - xy_b[None, :, 1]
            dxy_all = np.sqrt(dx * dx + dy * dy)
            ia, ib = np.nonzero(dxy_all <= 1.6 * reach_xy)
            if len(ia):
                dxy = dxy_all[ia, ib][:, None, None]  # (P, 1, 1)
                dz = np.abs(heights[:, None] - heights[None, :])[None]  # (1, H, H)
                move = c.w_move * np.sqrt(dxy**2 + dz**2)
                move = move + c.w_excess * (
                    np.maximum(dxy - reach_xy, 0.0) + np.maximum(dz - reach_z, 0.0)
                )
                mid_top = self.heightmap.clearance_top((xy_a[ia] + xy_b[ib]) / 2)[:, None, None]
                mid_z = ((heights[:, None] + heights[None, :]) / 2)[None]
                total = np.where(
                    mid_z > mid_top + c.vertical_margin, move + v_next[ib][:, None, :], np.inf
                )
                np.minimum.at(best, ia, total.min(axis=2))
        return np.where(np.isfinite(best), best, 1e3)

    def _build(self, first: int = 0, count: int | None = None) -> None:
        """V over the lattice layers ``first`` to ``first + count`` (default: all of the
        episode's); layers before ``first`` are left empty."""
        c = self.cfg
        heights = np.asarray(c.heights)
        layers = self.planned_frames // FRAMES_PER_STEP + c.extra_layers
        if count is not None:
            layers = min(layers, first + count)
        empty = (np.zeros((0, 2)), np.zeros((0, len(heights)), bool))
        points = [
            self._layer_points(self.layer_time(k)) if k >= first else empty for k in range(layers)
        ]

        def node_cost(k: int) -> np.ndarray:
            xy, valid = points[k]
            cost = np.full(valid.shape, np.inf)
            cost[valid] = self._node_cost(self._flatten(xy, valid, heights), self.layer_time(k))
            return cost

        grid_value: list[np.ndarray] = [np.zeros(0)] * layers
        grid_value[-1] = node_cost(layers - 1)
        for k in range(layers - 2, -1, -1):
            grid_value[k] = node_cost(k) + self._backup(
                points[k][0], points[k + 1][0], grid_value[k + 1]
            )
        self._lattice = [self._flatten(xy, valid, heights) for xy, valid in points]
        self._value = [v[valid] for v, (_, valid) in zip(grid_value, points, strict=True)]

    def ensure_value(self) -> None:
        """Build V now if it is not built yet. Its ray tests see the walkers where they are
        at the time, so V depends on when it is first built: a caller that may skip plans
        builds it where it would first have planned."""
        if self._value is None:
            self._build()

    def _soft_value(self, k: int, pos: np.ndarray) -> np.ndarray:
        """(N,) V_k looked up softly at positions (N, 3): min over nodes of V + w_snap*dist."""
        c = self.cfg
        k = min(k, len(self._lattice) - 1)
        nodes, v = self._lattice[k], self._value[k]
        tgt = self.target_xy(self.layer_time(k))
        if len(nodes) == 0:
            return self._shape_cost(pos, tgt)
        d = np.linalg.norm(pos[:, None, :] - nodes[None, :, :], axis=2)
        return np.min(v[None, :] + c.w_snap * d, axis=1)

    # --- executing -----------------------------------------------------------------------
    def _local_offsets(self) -> np.ndarray:
        c = self.cfg
        reach = self.limits.max_step_xy * c.step_fraction
        rows = []
        for r in c.local_radii:
            r = min(r, reach)
            n = 1 if r == 0 else c.local_directions
            for a in range(n):
                ang = 2 * math.pi * a / n + (math.pi / n if r > 2 else 0.0)
                for dz in c.local_dz:
                    rows.append((r * math.cos(ang), r * math.sin(ang), dz))
        return np.array(rows)

    def plan(
        self,
        pose: np.ndarray,
        t_now: float,
        horizon: int = ACTION_HORIZON,
        velocity: np.ndarray | None = None,
    ) -> np.ndarray:
        """(horizon, 4) world-frame deltas (dx, dy, dz, dyaw) from ``pose`` at ``t_now``
        with the vehicle's current ``velocity`` (3,) (zero if not given)."""
        self.ensure_value()
        pose = np.asarray(pose, dtype=np.float64)
        pos, yaw = pose[:3].copy(), float(pose[3])
        vel = np.zeros(3) if velocity is None else np.asarray(velocity, dtype=np.float64).copy()
        layer = int(round((t_now - PREROLL_S) / STEP_DT))
        deltas = np.zeros((horizon, 4))
        max_yaw = self.limits.max_step_yaw * self.cfg.step_fraction
        for j in range(horizon):
            k = layer + j + 1
            t_end = t_now + (j + 1) * STEP_DT
            delta, end_pos, vel = self._best_delta(pos, vel, yaw, k, t_end)
            bearing = math.atan2(*(self.target_xy(t_end) - end_pos[:2])[::-1])
            dyaw = float(np.clip(wrap_angle(bearing - yaw), -max_yaw, max_yaw))
            deltas[j, :3] = delta
            deltas[j, 3] = dyaw
            pos, yaw = end_pos, float(wrap_angle(yaw + dyaw))
        return deltas

    def _view_cost(self, ends: np.ndarray, yaw: float, t_end: float) -> np.ndarray:
        """(N,) penalty for end points (N, 3) from which the target would leave the image:
        vertically (fixed pitch) or horizontally (the yaw this step can reach)."""
        c = self.cfg
        tgt = self.target_xy(t_end)
        rel = np.array([tgt[0], tgt[1], TARGET_Z])[None, :] - ends
        off_v = self.off_vertical_view(ends, tgt)
        bearing_err = np.abs(
            (np.arctan2(rel[:, 1], rel[:, 0]) - yaw + math.pi) % (2 * math.pi) - math.pi
        )
        left = np.degrees(np.maximum(bearing_err - self.limits.max_step_yaw * c.step_fraction, 0.0))
        off_h = np.maximum(0.0, left - (math.degrees(self.k.hfov / 2) - 2 * c.view_margin_deg))
        return c.w_view * 4 * (off_v + off_h)

    def _best_delta(self, pos: np.ndarray, vel: np.ndarray, yaw: float, k: int, t_end: float):
        """Best (3,) delta toward layer k, where the vehicle will end and its velocity."""
        c, lim = self.cfg, self.limits
        goals = [pos[None, :] + self._offsets]
        kk = min(k, len(self._lattice) - 1)
        nodes = self._lattice[kk]
        if len(nodes):
            near = (
                np.linalg.norm(nodes[:, :2] - pos[None, :2], axis=1)
                <= lim.max_step_xy * c.step_fraction
            ) & (np.abs(nodes[:, 2] - pos[2]) <= lim.max_step_z * c.step_fraction)
            goals.append(nodes[near])
        goal = np.concatenate(goals, axis=0)
        goal[:, 2] = np.clip(
            goal[:, 2],
            max(lim.min_altitude + 0.5, c.min_height),
            min(lim.max_altitude, c.max_height),
        )
        deltas = goal - pos[None, :]
        path, end_vel = simulate_steps(pos, vel, deltas, lim)
        # The vehicle must also be able to stop afterwards: fly a hold step from each end
        # state, so there is always a feasible move at the next decision (no state from
        # which momentum alone carries it into an obstacle).
        hold, _ = simulate_steps_from(path[:, -1], end_vel, lim)
        full = np.concatenate([path, hold], axis=1)
        margin = np.min(full[..., 2] - self.heightmap.clearance_top(full[..., :2]), axis=1)
        here = float(pos[2] - self.heightmap.clearance_top(pos[None, :2])[0])
        # Inside the margin already (off the plan's assumptions): moves that do not make it
        # worse are allowed, so the vehicle can work its way out.
        feasible = margin > min(c.vertical_margin, here - 0.3)
        if not feasible.any():
            i = int(np.argmax(margin))
            return deltas[i], path[i, -1], end_vel[i]
        idx = np.flatnonzero(feasible)
        ends = path[idx, -1]
        cost = self._soft_value(k, ends) + c.w_move * np.linalg.norm(ends - pos[None, :], axis=1)
        cost += self._view_cost(ends, yaw, t_end)
        i = int(idx[int(np.argmin(cost))])
        return deltas[i], path[i, -1], end_vel[i]

    def start_pose(self, t0: float = 0.0) -> np.ndarray:
        """A collision-free start pose at the stand-off with line of sight, facing the
        target: the trail point behind it if that is clear, else the best of a ring."""
        tgt = self.target_xy(t0)
        z = self.preferred_z
        trail = self.trail_point(t0)
        horiz = math.sqrt(max(self.cfg.standoff**2 - (z - TARGET_Z) ** 2, 1.0))
        heading = math.atan2(tgt[1] - trail[1], tgt[0] - trail[0])
        angles = heading + math.pi + np.radians(np.arange(-180, 180, 10))
        ring = np.stack([tgt[0] + horiz * np.cos(angles), tgt[1] + horiz * np.sin(angles)], axis=1)
        cand = np.concatenate([trail[None, :], ring], axis=0)
        cand = np.concatenate([cand, np.full((len(cand), 1), z)], axis=1)
        ok = cand[:, 2] > self.heightmap.clearance_top(cand[:, :2]) + self.cfg.vertical_margin
        goals = np.array([[tgt[0], tgt[1], h] for h in (TARGET_Z, HEAD_Z, 0.12)])
        free = self.rays_free(cand, goals).mean(axis=1)
        off_trail = np.linalg.norm(cand[:, :2] - trail[None, :], axis=1)
        score = free * 10 - off_trail * 0.1 - (~ok) * 100
        best = int(np.argmax(score))
        if not ok[best]:  # nowhere clear at this height: go higher
            z = float(self.heightmap.clearance_top(cand[best, :2]) + self.cfg.vertical_margin + 1.0)
            cand[best, 2] = min(z, self.limits.max_altitude)
        p = cand[best]
        return np.array([p[0], p[1], p[2], math.atan2(tgt[1] - p[1], tgt[0] - p[0])])


class ForecastPlanner(ExpertPlanner):
    """The expert planning causally: up to the decision's time the target is where it
    walked (its past), beyond it where a forecast (forecast.py: its likeliest walk on the
    sidewalk graph, from its last ``motion_s`` seconds of motion) says; the DP is rebuilt at
    every ``plan``, on this decision's forecast, from the next layer to the episode's end
    (or over the next ``dp_layers`` only, about 1.8x faster)."""

    def __init__(
        self,
        base: ExpertPlanner,
        forecast: SidewalkForecast,
        motion_s: float = 1.0,
        dp_layers: int | None = None,
    ):
        super().__init__(
            base.client,
            base.heightmap,
            base.target,
            (base.road_x, base.road_y),
            base.k,
            base.planned_frames,
            base.limits,
            base.cfg,
        )
        self.forecast = forecast
        self.motion_s = motion_s
        self.dp_layers = dp_layers
        self._now: float | None = None
        self._ahead = None  # seconds ahead (T,) -> (T, 2) positions, from the last observe

    def observe(self, t_now: float) -> None:
        """Draw the forecast at the decision time ``t_now`` from the target's past."""
        self._now = None
        self._ahead = self.forecast.track(*self.target_motion(t_now, self.motion_s))
        self._now = t_now

    def target_xy(self, t: float) -> np.ndarray:
        if self._now is None or t <= self._now:
            return super().target_xy(t)
        return self._ahead(np.array([t - self._now]))[0]

    def plan(
        self,
        pose: np.ndarray,
        t_now: float,
        horizon: int = ACTION_HORIZON,
        velocity: np.ndarray | None = None,
    ) -> np.ndarray:
        if self._now != t_now:
            self.observe(t_now)
        self._build(first=int(round((t_now - PREROLL_S) / STEP_DT)) + 1, count=self.dp_layers)
        return super().plan(pose, t_now, horizon, velocity)
