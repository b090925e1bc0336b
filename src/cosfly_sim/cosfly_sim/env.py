"""TrackingEnv: the simulator's Python API (no ROS): reset(spec) -> frames, step(delta).

Timing (limits.py): a frame every FRAME_DT = 0.5 s; ``reset`` produces frames 0..4 with the
UAV hovering at the start pose while the target already walks. Decision step k (0-based)
is decided on frames 5k..5k+4 and its delta is flown over frames 5(k+1)..5(k+1)+4, so an
episode of F planned frames executes F/5 - 1 steps. The UAV moves in SUBSTEP_DT substeps
between frames; collisions are checked at every substep and end the episode.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import numpy as np
import pybullet as pb

from .camera import DEFAULT_CAMERA, Camera, CameraIntrinsics
from .correction import ChunkCorrector, CorrectionConfig
from .episode import EpisodeSpec, spec_problems
from .expert import ExpertPlanner
from .limits import FRAME_DT, FRAMES_PER_STEP
from .pedestrians import Appearance, Pedestrian, sample_appearance
from .uav import SUBSTEP_DT, UavBody, WaypointFollower
from .visibility import FrameTruth, RayHit, cast_rays, frame_truth, project_box
from .world.layout import CityLayout, generate_layout
from .world.routes import RouteWalker, SidewalkGraph, sample_route, sidewalk_graph
from .world.scene import BodyInfo, Scene, build_scene

__all__ = [
    "RayHit",
    "FrameTruth",
    "FrameRecord",
    "StepResult",
    "TrackingEnv",
    "CameraIntrinsics",
    "target_appearance",
    "expert_rollout",
]

NUM_DISTRACTORS = 8
MAX_MAP_REUSES = 50


@dataclass
class FrameRecord:
    frame: int
    stamp: float
    image: np.ndarray | None  # (360, 640, 3) uint8 RGB, or the view size; None when render=False
    uav_pose: np.ndarray  # (4,) x, y, z, yaw (map) at this frame
    truth: FrameTruth


@dataclass
class StepResult:
    frames: list[FrameRecord]  # the frames this step produced (fewer if it collided)
    step: int  # decision steps executed so far
    done: bool  # planned length reached or collision
    collision: bool
    collided_with: str  # name of the body hit, "" if none


def target_appearance(seed: int) -> Appearance:
    """The target's clothing is a function of the episode seed alone, so the prompt stored
    in a suite always matches what the camera shows."""
    return sample_appearance(np.random.default_rng([seed, 7]))


@dataclass
class World:
    """One loaded map: its layout, PyBullet scene and sidewalk graph."""

    layout: CityLayout
    scene: Scene
    graph: SidewalkGraph
    family: str
    seed: int


class TrackingEnv:
    """One PyBullet client (DIRECT, no GUI) running one episode at a time.

    render=False skips the camera (truth and rays are still computed), which is how suites
    are graded. seed_offset changes the distractors' routes and clothing without touching
    the target, its route or the prompt (suites are graded with seed_offset=0).

    view=(width, height) renders each frame at that lower resolution (``Camera.render_view``)
    instead of the camera's own; ``render_region`` then renders any full-resolution part of
    the newest frame on demand. That is what a model consumes (downscaled frames and a crop),
    for a fraction of the cost (docs/benchmarks.md, "model view").

    correction: the settings of the correction teacher (``corrected_chunk``).
    """

    def __init__(
        self,
        render: bool = True,
        seed_offset: int = 0,
        camera: CameraIntrinsics = DEFAULT_CAMERA,
        view: tuple[int, int] | None = None,
        correction: CorrectionConfig | None = None,
    ):
        if view is not None and (camera.width % view[0] or camera.height % view[1]
                                 or camera.width // view[0] != camera.height // view[1]):  # fmt: skip
            raise ValueError(
                f"view {view[0]}x{view[1]} must be {camera.width}x{camera.height} divided by "
                "one whole number"
            )
        self.render = render
        self.view = view
        self.seed_offset = int(seed_offset)
        self.client = pb.connect(pb.DIRECT)
        self.intrinsics = camera
        self.camera = Camera(self.client, camera)
        self.world: World | None = None
        self.spec: EpisodeSpec | None = None
        self.frame_index = 0
        self.step_index = 0
        self.done = True
        self.collided_with = ""
        self.follower = WaypointFollower()
        self.uav: UavBody | None = None
        self.target: Pedestrian | None = None
        self.distractors: list[Pedestrian] = []
        self.expert: ExpertPlanner | None = None
        self.correction = correction or CorrectionConfig()
        self.corrector: ChunkCorrector | None = None
        self._names: dict[int, BodyInfo] = {}
        self._path_cache: dict[str, np.ndarray] = {}
        self._reuses = 0
        self._newest_pose: np.ndarray | None = None  # the pose the newest frame was seen from

    # --- episode lifecycle --------------------------------------------------------------
    def close(self) -> None:
        if self.client >= 0:
            pb.disconnect(self.client)
            self.client = -1

    def __del__(self):
        with contextlib.suppress(Exception):  # interpreter shutdown may have torn pybullet down
            self.close()

    def load_map(self, family: str, seed: int) -> World:
        """Build (or keep) the map; pedestrians and the UAV are (re)spawned per episode."""
        same_map = self.world is not None and (self.world.family, self.world.seed) == (family, seed)
        # PyBullet keeps the visual shapes of removed bodies until resetSimulation, so a long
        # run of episodes on one map (RL) rebuilds it now and then to bound memory.
        if same_map and self._reuses < MAX_MAP_REUSES:
            self._reuses += 1
            for ped in [self.target, *self.distractors]:
                if ped is not None:
                    pb.removeBody(ped.body, physicsClientId=self.client)
            if self.uav is not None:
                pb.removeBody(self.uav.body, physicsClientId=self.client)
        else:
            self._reuses = 0
            pb.resetSimulation(physicsClientId=self.client)
            layout = generate_layout(family, seed)
            scene = build_scene(layout, self.client)
            self.world = World(layout, scene, sidewalk_graph(layout), family, seed)
        self.target, self.distractors, self.uav = None, [], None
        return self.world

    def reset(self, spec: EpisodeSpec) -> list[FrameRecord]:
        problems = spec_problems(spec.to_dict())
        if problems:
            raise ValueError("invalid episode: " + "; ".join(problems))
        world = self.load_map(spec.map_family, spec.map_seed)
        self.spec = spec
        appearance = target_appearance(spec.seed)
        if not spec.prompt:
            spec.prompt = appearance.prompt()
        walker = RouteWalker(spec.route, spec.target_speed, spec.stops)
        self.target = Pedestrian(self.client, appearance, walker, "target", is_target=True)
        self.distractors = self._spawn_distractors(world, spec, appearance)
        self.uav = UavBody(self.client)
        self._names = dict(world.scene.bodies)
        self._names[self.target.body] = BodyInfo("pedestrian", "target")
        for ped in self.distractors:
            self._names[ped.body] = BodyInfo("pedestrian", ped.name)
        self.follower.reset(np.asarray(spec.start_pose, dtype=np.float64))
        self.expert = ExpertPlanner(
            self.client,
            world.scene.heightmap,
            walker,
            (world.layout.road_x, world.layout.road_y),
            self.intrinsics,
            planned_frames=spec.planned_frames,
        )
        self.corrector = ChunkCorrector(self.expert, self.correction, graph=world.graph)
        self.frame_index = 0
        self.step_index = 0
        self.done = False
        self.collided_with = ""
        hit = self.uav.contacts(self.follower.state.position)
        if hit:
            self._collide(hit)
        return [self._produce_frame() for _ in range(FRAMES_PER_STEP)]

    def _spawn_distractors(
        self, world: World, spec: EpisodeSpec, target: Appearance
    ) -> list[Pedestrian]:
        rng = np.random.default_rng([spec.seed, self.seed_offset, 11])
        route = np.asarray(spec.route)
        nodes = sorted(world.graph.points)
        node_xy = np.array([world.graph.points[n] for n in nodes])
        peds = []
        for k in range(NUM_DISTRACTORS):
            # Start near a random point of the target's route so distractors share its streets.
            anchor = route[int(rng.integers(len(route)))] + rng.normal(0, 25, size=2)
            start = nodes[int(np.argmin(np.linalg.norm(node_xy - anchor, axis=1)))]
            path = sample_route(world.graph, rng, 200.0, start=start)
            walker = RouteWalker(path, float(rng.uniform(0.9, 1.5)), t0=float(-rng.uniform(0, 30)))
            looks = sample_appearance(rng, avoid_top=target.top_colour)
            peds.append(Pedestrian(self.client, looks, walker, f"pedestrian_{k}", is_target=False))
        return peds

    # --- stepping -----------------------------------------------------------------------
    def step(self, delta: np.ndarray) -> StepResult:
        if self.spec is None:
            raise RuntimeError("reset() before step()")
        delta = np.asarray(delta, dtype=np.float64).reshape(-1)
        if delta.shape != (4,):
            raise ValueError(f"delta must have 4 values (dx, dy, dz, dyaw), got {delta.shape}")
        if not np.all(np.isfinite(delta)):
            raise ValueError(f"delta must be finite, got {delta.tolist()}")
        if self.done:
            raise RuntimeError("episode is done; call reset()")
        self.follower.command(delta)
        frames = []
        substeps = int(round(FRAME_DT / SUBSTEP_DT))
        for _ in range(FRAMES_PER_STEP):
            for _ in range(substeps):
                state = self.follower.substep(SUBSTEP_DT)
                hit = self.uav.contacts(state.position)
                if hit:
                    self._collide(hit)
                    break
            if self.done:
                break
            frames.append(self._produce_frame())
            if self.frame_index >= self.spec.planned_frames:
                self.done = True
                break
        self.step_index += 1
        return StepResult(
            frames, self.step_index, self.done, bool(self.collided_with), self.collided_with
        )

    def _collide(self, bodies: list[int]) -> None:
        info = self._names.get(bodies[0])
        self.collided_with = info.name if info else f"body_{bodies[0]}"
        self.done = True

    def _produce_frame(self) -> FrameRecord:
        f = self.frame_index
        stamp = f * FRAME_DT
        pose = self.follower.state.pose()
        record = self._observe(f, stamp, pose)
        self.frame_index += 1
        return record

    def _observe(self, frame: int, stamp: float, pose: np.ndarray) -> FrameRecord:
        self.target.update(stamp)
        for ped in self.distractors:
            ped.update(stamp)
        self.uav.place(pose[:3])
        image = None
        if self.render:
            image = (
                self.camera.render(pose)
                if self.view is None
                else self.camera.render_view(pose, *self.view)
            )
        truth = self.truth(frame, stamp, pose)
        self._newest_pose = pose.copy()
        return FrameRecord(frame, stamp, image, pose.copy(), truth)

    def truth(self, frame: int, stamp: float, pose: np.ndarray) -> FrameTruth:
        """Truth of the current scene state seen from ``pose`` (the target is already at
        ``stamp``)."""
        eye = np.asarray(pose[:3], dtype=np.float64)
        points = self.target.key_points(eye)
        rays = cast_rays(self.client, eye, points, self._describe)
        uv, depth = self.camera.project(pose, self.target.silhouette())
        in_view, box = project_box(uv, depth, self.intrinsics.width, self.intrinsics.height)
        distance = float(np.linalg.norm(points["centre"] - eye))
        return frame_truth(frame, stamp, in_view, box, rays, distance, self.target.pose)

    def _describe(self, body: int) -> tuple[str, str]:
        info = self._names.get(body)
        return (info.kind, info.name) if info else ("unknown", f"body_{body}")

    # --- expert, camera, external vehicle ------------------------------------------------
    @property
    def uav_pose(self) -> np.ndarray:
        return self.follower.state.pose()

    def expert_chunk(self, horizon: int = 8) -> np.ndarray:
        """(8, 4) privileged expert chunk from the current UAV pose."""
        if self.expert is None:
            raise RuntimeError("reset() before expert_chunk()")
        t_now = max(self.frame_index - 1, 0) * FRAME_DT
        return self.expert.plan(self.uav_pose, t_now, horizon, self.follower.state.velocity)

    def corrected_chunk(self, chunk: np.ndarray) -> np.ndarray:
        """(H, 4) the privileged, causal correction of ``chunk`` from the current UAV pose
        (correction.py: the same path shifted to where it keeps the line of sight)."""
        if self.corrector is None:
            raise RuntimeError("reset() before corrected_chunk()")
        t_now = max(self.frame_index - 1, 0) * FRAME_DT
        return self.corrector.correct(chunk, self.uav_pose, t_now, self.follower.state.velocity)

    def restore_scene(self, stamp: float, pose: np.ndarray) -> None:
        """Put the target, the distractors and the UAV's body where they were when the
        frame at ``stamp`` was produced with the UAV at ``pose`` (the walkers are functions
        of time), so that ray tests after reset() answer as they did in the episode: how a
        cached decision is labelled again without flying it."""
        if self.spec is None:
            raise RuntimeError("reset() before restore_scene()")
        self.target.update(stamp)
        for ped in self.distractors:
            ped.update(stamp)
        self.uav.place(np.asarray(pose, np.float64)[:3])

    def expert_path(self) -> np.ndarray:
        """(F, 4) UAV poses of the expert rollout, one per planned frame."""
        if self.spec is None:
            raise RuntimeError("reset() before expert_path()")
        if self.spec.expert_path is not None:
            return np.asarray(self.spec.expert_path, dtype=np.float64).copy()
        key = self.spec.episode_id
        if key not in self._path_cache:
            path, _, _ = expert_rollout(self.spec)
            self._path_cache[key] = path
        return self._path_cache[key].copy()

    def render_region(self, x0: int, y0: int, width: int, height: int) -> np.ndarray:
        """(height, width, 3) uint8: full-resolution pixels [x0, x0 + width) x [y0, y0 +
        height) of the newest frame (the scene has not moved since it was produced)."""
        if self._newest_pose is None:
            raise RuntimeError("reset() before render_region()")
        return self.camera.render_region(self._newest_pose, x0, y0, width, height)

    def camera_info(self) -> CameraIntrinsics:
        return self.intrinsics

    def render_at(self, uav_pose: np.ndarray, stamp: float) -> FrameRecord:
        """External-vehicle mode: the target walks to ``stamp``, the UAV is placed at the
        given pose (from an autopilot), and the frame is rendered with its truth."""
        if self.spec is None:
            raise RuntimeError("reset() before render_at()")
        pose = np.asarray(uav_pose, dtype=np.float64).reshape(-1)
        if pose.shape != (4,) or not np.all(np.isfinite(pose)) or not math.isfinite(stamp):
            raise ValueError("uav_pose must be 4 finite values and stamp finite")
        frame = int(round(stamp / FRAME_DT))
        return self._observe(frame, float(stamp), pose)


def expert_rollout(
    spec: EpisodeSpec, env: TrackingEnv | None = None, stop=None
) -> tuple[np.ndarray, list[FrameTruth], str]:
    """Fly the expert through a whole episode without rendering.

    Returns the (F, 4) pose path (padded with the last pose if it ended early), the truth
    of every executed frame and the name of what it collided with ("" if nothing).
    ``stop(truths) -> bool``, called after every step, may end the rollout early (the
    suite generator stops once an episode can only land in grades it no longer needs).
    """
    own = env is None
    env = env or TrackingEnv(render=False)
    try:
        frames = env.reset(spec)
        while not env.done:
            frames += env.step(env.expert_chunk(horizon=1)[0]).frames
            if stop is not None and stop([f.truth for f in frames]):
                break
        poses = [f.uav_pose for f in frames]
        while len(poses) < spec.planned_frames:
            poses.append(poses[-1])
        return np.array(poses[: spec.planned_frames]), [f.truth for f in frames], env.collided_with
    finally:
        if own:
            env.close()
