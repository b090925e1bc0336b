"""The privileged, causal correction of a given chunk: DAgger's labeller for a student
that predicts a residual over an action prior.

The full expert (expert.py) flies its own strategy (a 28 m lattice chosen with the
target's whole future), so its chunk differs from a prior's by large, multimodal amounts
that depend on knowledge the student does not have. This labeller instead keeps the
prior's chunk and asks only where nearby the same path would keep the line of sight: it
shifts the whole chunk by one offset (along, sideways, up, in the UAV's heading frame),
chosen from a small grid by the map's ray tests to where the target will be over the
next steps, predicted at constant velocity from its last second of motion (causal: no
knowledge of its future route), and it refuses offsets that come closer than a margin to
the inflated obstacle map. The residual it labels is that offset, ramped in over the first
two steps: small, low-dimensional, and caused by occluders the camera can see.

Variants, each a ``CorrectionConfig`` field that ``--teacher-set`` / ``relabel --set``
reach (off by default; docs/model-card.md, v15, scores each as a teacher): the prior's own
path stays admissible where it is not clear (``keep_prior_path``: moves for the line of
sight only), the target's true route instead of its forecast (``true_future``: not causal),
headings turned to the target (``aim_yaw``), the vertical field of view as part of
seeing it (``in_view``), and the switch teacher (``expert_switch_steps``: the privileged
expert's own chunk where it sees the target at more step ends; not causal, v16), made
causal with ``causal_switch`` (the expert planning on the target's likeliest walk on the
sidewalk graph, forecast.py, and the switch counted on that walk; v17).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .expert import TARGET_Z, ExpertPlanner, ForecastPlanner
from .forecast import SidewalkForecast, polyline_points
from .limits import STEP_DT, UAV_LIMITS, UavLimits, wrap_angle
from .overrides import apply_overrides
from .pedestrians import HEAD_Z
from .world.routes import SidewalkGraph


@dataclass(frozen=True)
class CorrectionConfig:
    along_m: tuple[float, ...] = (-3.0, 0.0, 3.0)
    lateral_m: tuple[float, ...] = (-6.0, -3.0, 0.0, 3.0, 6.0)
    vertical_m: tuple[float, ...] = (-2.0, 0.0, 2.0, 4.0)
    step_weights: tuple[float, ...] = (1.0, 0.7, 0.5, 0.3)  # the next steps' visibility
    w_offset: float = 0.03  # per metre of offset: stay on the prior when nothing is gained
    clearance_m: float = 1.5  # above the inflated obstacle tops
    max_altitude: float = 24.0
    ramp: tuple[float, ...] = (0.6, 0.4)  # how the offset is spread over the first steps
    motion_s: float = 1.0  # the target's velocity from its last this-many seconds
    # Where the prior's own path is not clear of the inflated map, keep it admissible, so
    # that the teacher moves for a better line of sight only, never for clearance alone.
    keep_prior_path: bool = False
    # Score the offsets against where the target will really be (its route is known to the
    # simulator), not its constant-velocity forecast: a non-causal teacher.
    true_future: bool = False
    # Score them against the target's likeliest walk on the sidewalk graph (forecast.py)
    # instead of its constant-velocity forecast: causal, the map and its past only.
    sidewalk_forecast: bool = False
    # Turn each step's heading to the target's forecast position seen from the shifted
    # path (within the yaw rate), instead of keeping the prior's headings.
    aim_yaw: bool = False
    # Count a step's line of sight only where the target is also inside the camera's
    # vertical field of view (fixed pitch): not too steep below, not too far ahead.
    in_view: bool = False
    # The switch teacher: where the privileged expert's own chunk keeps the target (its
    # true route) in sight at more of the chunk's step ends than the corrected prior's,
    # by at least this many, label the expert's chunk instead (inf: never).
    expert_switch_steps: float = math.inf
    # ... made causal: the switch's expert plans on the target's likeliest walk on the
    # sidewalk graph from its last motion_s seconds (its past and the map only), and the
    # step ends are counted on that walk, not on where the target will really be.
    causal_switch: bool = False
    # ... and counted as an expectation over the target's walks through its next this many
    # corners, each branch at its probability (0: on its likeliest walk only).
    switch_corners: int = 0
    # The causal switch's DP over the next this many lattice layers only (0: to the end).
    switch_dp_layers: int = 0

    def with_overrides(self, items) -> CorrectionConfig:
        """A copy with ``FIELD=VALUE`` strings applied (a grid or weight tuple written
        comma-separated); ValueError names a field or value that does not parse."""
        return apply_overrides(self, items)


class ChunkCorrector:
    def __init__(
        self,
        planner: ExpertPlanner,
        config: CorrectionConfig = CorrectionConfig(),
        limits: UavLimits = UAV_LIMITS,
        graph: SidewalkGraph | None = None,
    ) -> None:
        self.planner = planner
        self.cfg = config
        self.limits = limits
        needs_graph = config.causal_switch or config.sidewalk_forecast
        if needs_graph and graph is None:
            raise ValueError("causal_switch and sidewalk_forecast need the map's sidewalk graph")
        self.forecast = SidewalkForecast(graph) if needs_graph else None
        # Who plans the switch's chunk and says where the target will be for its count.
        self.judge = planner
        if config.causal_switch:
            self.judge = ForecastPlanner(
                planner, self.forecast, config.motion_s, config.switch_dp_layers or None
            )
        self.offsets = np.array(
            [(a, lat, dz) for a in config.along_m for lat in config.lateral_m
             for dz in config.vertical_m], np.float64)  # fmt: skip
        zero = np.flatnonzero(~self.offsets.any(axis=1))
        if config.keep_prior_path and not len(zero):
            raise ValueError("keep_prior_path needs the zero offset in the grids")
        self.zero = int(zero[0]) if len(zero) else -1

    def target_forecast(self, t: float, k: int | None = None) -> np.ndarray:
        """(K, 2) the target's xy over the next K steps (default: the scored ones), at its
        velocity of the last ``motion_s`` seconds (causal), along its likeliest walk at that
        speed (``sidewalk_forecast``; causal), or where it will be (``true_future``)."""
        k = k or len(self.cfg.step_weights)
        if self.cfg.true_future:
            return self.target_route(t, k)
        steps = np.arange(1, k + 1) * STEP_DT
        now, vel = self.planner.target_motion(t, self.cfg.motion_s)
        if self.forecast is not None and self.cfg.sidewalk_forecast:
            return self.forecast.track(now, vel)(steps)
        return now[None, :] + vel[None, :] * steps[:, None]

    def target_route(self, t: float, k: int, planner: ExpertPlanner | None = None) -> np.ndarray:
        """(K, 2) where the target will really be over the next K steps (not causal), or
        where ``planner`` (a ForecastPlanner) says it will be."""
        planner = planner or self.planner
        return np.stack([planner.target_xy(t + j * STEP_DT) for j in range(1, k + 1)])

    @staticmethod
    def sight_points(tgt: np.ndarray) -> np.ndarray:
        """(K, 2, 3) the target's centre and head above its xy positions ``tgt`` (K, 2)."""
        k = len(tgt)
        return np.stack([np.c_[tgt, np.full(k, TARGET_Z)], np.c_[tgt, np.full(k, HEAD_Z)]], 1)

    def scores(self, chunk: np.ndarray, pose: np.ndarray, t: float) -> np.ndarray:
        """(N,) the weighted visibility of each offset's path over the next K steps, less
        its size; -inf where the shifted path is not clear of obstacles."""
        c = self.cfg
        k = len(c.step_weights)
        yaw = float(pose[3])
        fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        left = np.array([-fwd[1], fwd[0], 0.0])
        up = np.array([0.0, 0.0, 1.0])
        shift = self.offsets @ np.stack([fwd, left, up])  # (N, 3) map frame
        path = np.asarray(pose[:3], np.float64) + np.cumsum(chunk[:k, :3], axis=0)  # (K, 3)
        pos = path[None, :, :] + shift[:, None, :]  # (N, K, 3)
        tgt = self.target_forecast(t)
        goals = np.broadcast_to(self.sight_points(tgt)[None], (len(shift), k, 2, 3)).reshape(
            -1, 2, 3
        )
        free = self.planner.rays_free(pos.reshape(-1, 3), goals).mean(1).reshape(-1, k)
        if c.in_view:
            free = free * (self.planner.off_vertical_view(pos, tgt[None]) == 0)
        top = self.planner.heightmap.clearance_top(pos[..., :2].reshape(-1, 2)).reshape(-1, k)
        clear = ((pos[..., 2] > top + c.clearance_m) & (pos[..., 2] < c.max_altitude)).all(1)
        if c.keep_prior_path:
            clear[self.zero] = True
        score = free @ np.asarray(c.step_weights) - c.w_offset * np.linalg.norm(shift, axis=1)
        return np.where(clear, score, -np.inf)

    def correct(
        self, chunk: np.ndarray, pose: np.ndarray, t: float, velocity: np.ndarray | None = None
    ) -> np.ndarray:
        """(H, 4) the chunk shifted by the best offset (not shifted if none is clear), its
        headings turned to the target with ``aim_yaw``; or the expert's chunk from ``pose``
        and ``velocity`` (3,) where ``expert_switch_steps`` says it sees more (counted on
        the target's route, or on its forecast walk with ``causal_switch``)."""
        out = self._shifted(chunk, pose, t)
        need = self.cfg.expert_switch_steps
        if not math.isfinite(need):
            return out
        pose, judge = np.asarray(pose, np.float64), self.judge
        if isinstance(judge, ForecastPlanner):
            judge.observe(t)
        else:  # the privileged expert's V, built where the first plan would have been
            judge.ensure_value()
        seen = self.switch_count(out, pose, t)
        if seen > len(out) - need:  # no room left to see more by that many: skip the plan
            return out
        expert = judge.plan(pose, t, len(out), velocity)
        if self.switch_count(expert, pose, t) - seen >= need:
            return expert
        return out

    def switch_count(self, chunk: np.ndarray, pose: np.ndarray, t: float) -> float:
        """The step ends the switch counts for ``chunk``: seen on the target's route, on its
        likeliest walk (``causal_switch``), or expected over its walks through the next
        ``switch_corners`` corners."""
        judge, corners = self.judge, self.cfg.switch_corners
        if not isinstance(judge, ForecastPlanner) or corners <= 0:
            return self.seen_steps(chunk, pose, t, judge)
        now, vel = self.planner.target_motion(t, self.cfg.motion_s)
        walks = judge.forecast.walks(now, vel, corners)
        if not walks:
            return self.seen_steps(chunk, pose, t, judge)
        ahead = float(np.hypot(*vel)) * np.arange(1, len(chunk) + 1) * STEP_DT
        return sum(
            p * float(self.seen_mask(chunk, pose, polyline_points(w, ahead)).sum())
            for p, w in walks
        )

    def seen_steps(
        self, chunk: np.ndarray, pose: np.ndarray, t: float, planner: ExpertPlanner | None = None
    ) -> int:
        """How many of ``chunk``'s step ends see the target where it will really be (or
        where ``planner`` forecasts it): rays to its centre and head free, inside the
        vertical view and the horizontal field of view (the chunk's own headings)."""
        return int(self.seen_mask(chunk, pose, self.target_route(t, len(chunk), planner)).sum())

    def seen_mask(self, chunk: np.ndarray, pose: np.ndarray, tgt: np.ndarray) -> np.ndarray:
        """(H,) which of ``chunk``'s step ends see the target at ``tgt`` (H, 2)."""
        pose = np.asarray(pose, np.float64)
        path = pose[:3] + np.cumsum(chunk[:, :3], axis=0)  # (H, 3)
        yaws = pose[3] + np.cumsum(chunk[:, 3])
        free = self.planner.rays_free(path, self.sight_points(tgt)).mean(1) >= 0.5
        rel = tgt - path[:, :2]
        bearing = np.abs(wrap_angle(np.arctan2(rel[:, 1], rel[:, 0]) - yaws))
        half_h = self.planner.k.hfov / 2 - math.radians(self.planner.cfg.view_margin_deg)
        inside = (self.planner.off_vertical_view(path, tgt) == 0) & (bearing < half_h)
        return free & inside

    def _shifted(self, chunk: np.ndarray, pose: np.ndarray, t: float) -> np.ndarray:
        out = np.asarray(chunk, np.float64).copy()
        pose = np.asarray(pose, np.float64)
        score = self.scores(out, pose, t)
        if np.isfinite(score).any():
            yaw = float(pose[3])
            a, lat, dz = self.offsets[int(np.argmax(score))]
            shift = np.array([a * math.cos(yaw) - lat * math.sin(yaw),
                              a * math.sin(yaw) + lat * math.cos(yaw), dz])  # fmt: skip
            lim = self.limits
            for j, frac in enumerate(self.cfg.ramp[: len(out)]):
                out[j, :3] += frac * shift
                n = float(np.hypot(out[j, 0], out[j, 1]))
                if n > lim.max_step_xy:
                    out[j, :2] *= lim.max_step_xy / n
                out[j, 2] = float(np.clip(out[j, 2], -lim.max_step_z, lim.max_step_z))
        if self.cfg.aim_yaw:
            self.aim(out, pose, t)
        return out

    def aim(self, chunk: np.ndarray, pose: np.ndarray, t: float) -> None:
        """Set ``chunk``'s yaw deltas, in place, to face the target's forecast position
        from each step's end, as far as the yaw rate allows."""
        path = np.asarray(pose[:3], np.float64) + np.cumsum(chunk[:, :3], axis=0)
        rel = self.target_forecast(t, len(chunk)) - path[:, :2]
        yaw, most = float(pose[3]), self.limits.max_step_yaw
        for j in range(len(chunk)):
            dyaw = float(np.clip(wrap_angle(math.atan2(rel[j, 1], rel[j, 0]) - yaw), -most, most))
            chunk[j, 3] = dyaw
            yaw = float(wrap_angle(yaw + dyaw))
