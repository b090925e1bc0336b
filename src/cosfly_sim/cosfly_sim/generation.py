"""Sampling candidate episodes and grading them with the expert rollout."""

from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from .env import TrackingEnv, expert_rollout, target_appearance
from .episode import GRADES, EpisodeSpec, grade, occ_streak_seconds
from .expert import ExpertPlanner
from .limits import FRAME_DT
from .world.routes import TARGET_CROSSING_PROB, RouteWalker, sample_route
from .world.scene import prop_boxes

MAX_OCC_RATE = 0.70
GRADE_RANGES = {"Easy": (0.0, 0.05), "Medium": (0.05, 0.20), "Hard": (0.20, MAX_OCC_RATE + 1e-9)}


@dataclass
class Graded:
    spec: EpisodeSpec | None  # None when dropped
    reason: str  # "" when kept, else why it was dropped
    occ_rate: float
    seconds: float = 0.0


def candidate_rng(suite: str, family: str, map_seed: int, seed: int) -> np.random.Generator:
    return np.random.default_rng(zlib.crc32(f"{suite}|{family}|{map_seed}|{seed}".encode()))


OCCLUDER_KINDS = ("tree", "bus_shelter", "banner")


def occluder_exposure(layout, route, step: float = 2.0) -> float:
    """How much of a route runs under or beside occluders: route samples (every ``step``
    m) inside the grown footprint of a tree, bus shelter or banner, plus 3 per turn (a
    corner is where buildings cut the line of sight)."""
    boxes = getattr(layout, "_occluder_boxes", None)
    if boxes is None:
        rows = [b[:4] for p in layout.props if p.kind in OCCLUDER_KINDS for b in prop_boxes(p)]
        boxes = np.array(rows) if rows else np.zeros((0, 4))
        layout._occluder_boxes = boxes
    pts = np.asarray(route, dtype=np.float64)
    samples = []
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        n = max(1, int(np.linalg.norm(b - a) / step))
        samples.append(a + (b - a) * (np.arange(n)[:, None] / n))
    xy = np.concatenate(samples)
    grow = 1.0
    inside = (
        (xy[:, None, 0] >= boxes[None, :, 0] - grow)
        & (xy[:, None, 0] <= boxes[None, :, 1] + grow)
        & (xy[:, None, 1] >= boxes[None, :, 2] - grow)
        & (xy[:, None, 1] <= boxes[None, :, 3] + grow)
    )
    return float(inside.any(axis=1).sum() + 3 * (len(pts) - 2))


def sample_spec(
    env: TrackingEnv,
    suite: str,
    family: str,
    map_seed: int,
    seed: int,
    planned_frames: int = 180,
    route_choices: int = 1,
) -> EpisodeSpec:
    """A candidate episode (route, speed, stops, start pose), ungraded.

    route_choices > 1 samples that many routes and keeps the one most exposed to
    occluders ("routes that pass behind occluders"), which is how the generator finds
    enough Medium and Hard episodes in open maps. With 1 the draw is the plain one."""
    world = env.load_map(family, map_seed)
    rng = candidate_rng(suite, family, map_seed, seed)
    speed = float(rng.uniform(1.0, 1.6))
    duration = planned_frames * FRAME_DT
    stops: list[tuple[float, float]] = []
    if rng.random() < 0.4:
        for _ in range(int(rng.integers(1, 3))):
            stops.append((float(rng.uniform(10, speed * duration * 0.7)), float(rng.uniform(3, 8))))
    stops.sort()
    walk = speed * (duration - sum(d for _, d in stops)) + 10.0
    route = sample_route(
        world.graph,
        rng,
        walk,
        crossing_prob=float(rng.uniform(*TARGET_CROSSING_PROB)),
        inner_bias=world.layout.params.blocks,
    )
    if route_choices > 1:
        options = [route] + [
            sample_route(
                world.graph, rng, walk, crossing_prob=0.4, inner_bias=world.layout.params.blocks
            )
            for _ in range(route_choices - 1)
        ]
        route = max(options, key=lambda r: occluder_exposure(world.layout, r))
    walker = RouteWalker(route, speed, stops)
    planner = ExpertPlanner(
        env.client,
        world.scene.heightmap,
        walker,
        (world.layout.road_x, world.layout.road_y),
        env.intrinsics,
    )
    start = planner.start_pose(0.0)
    return EpisodeSpec(
        episode_id=f"{suite}-{family}-{map_seed}-{seed}",
        suite=suite,
        map_family=family,
        map_seed=map_seed,
        route=[(round(x, 3), round(y, 3)) for x, y in route],
        target_speed=round(speed, 3),
        stops=[(round(s, 2), round(d, 2)) for s, d in stops],
        start_pose=tuple(round(float(v), 4) for v in start),
        planned_frames=planned_frames,
        seed=int(seed),
        prompt=target_appearance(seed).prompt(),
    )


def grade_candidate(
    env: TrackingEnv,
    suite: str,
    family: str,
    map_seed: int,
    seed: int,
    planned_frames: int = 180,
    route_choices: int = 1,
    needed: tuple[str, ...] = GRADES,
) -> Graded:
    """Sample, roll out the expert without rendering, grade; drop collisions and > 70%.

    ``needed``: the grades still wanted; the rollout stops early (reason "not needed") as
    soon as its final occ_rate can no longer fall in one of them."""

    def hopeless(truths) -> bool:
        occ = sum(t.occluded for t in truths)
        lo, hi = occ / planned_frames, (occ + planned_frames - len(truths)) / planned_frames
        if lo > MAX_OCC_RATE:
            return True
        return not any(GRADE_RANGES[g][0] <= hi and lo < GRADE_RANGES[g][1] for g in needed)

    spec = sample_spec(env, suite, family, map_seed, seed, planned_frames, route_choices)
    path, truths, collided = expert_rollout(
        spec, env, stop=hopeless if set(needed) != set(GRADES) else None
    )
    occ = [t.occluded for t in truths]
    occ_rate = float(np.mean(occ)) if occ else 1.0
    if len(truths) < planned_frames and not collided and hopeless(truths):
        return Graded(None, "not needed (stopped early)", occ_rate)
    if collided:
        return Graded(None, f"expert collided with {collided}", occ_rate)
    if len(truths) < planned_frames:
        return Graded(None, "rollout ended early", occ_rate)
    if occ_rate > MAX_OCC_RATE:
        return Graded(None, f"occ_rate {occ_rate:.2f} > {MAX_OCC_RATE}", occ_rate)
    spec.difficulty = grade(occ_rate)
    spec.occ_rate = round(occ_rate, 4)
    spec.occ_streak_s = occ_streak_seconds(occ)
    spec.expert_path = path
    return Graded(spec, "", occ_rate)
