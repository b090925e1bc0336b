"""Expert rollouts on the train split -> trajectory records (records.py) on disk.

One worker process per core, each with its own TrackingEnv (PyBullet DIRECT client). A
rollout flies the privileged expert: at each decision step it records ``expert_chunk()``
(8, 4) and executes its first delta, exactly as the expert node does. Every frame is saved
as a lossless PNG (so a stored frame decodes to the very pixels the tracker gets live) with
its truth, its ray hits, the UAV's clearance to the nearest obstacle (PyBullet
``getClosestPoints`` between the UAV's collision sphere and the scene's static bodies) and,
on the last frame of each decision step, how many other pedestrians are in the image.

Resumable: a trajectory whose ``trajectory.json`` exists is skipped; a half-written one
(frames without the record) is redone from scratch.
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
import shutil
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pybullet as pb
from PIL import Image

from cosfly_policy.training.records import (
    FRAMES_DIR,
    RECORD_FILE,
    FrameInfo,
    TrajectoryRecord,
    frame_name,
)

log = logging.getLogger(__name__)

CLEARANCE_RADIUS_M = 15.0
"""Obstacles farther than this count as 'none near' (clearance inf)."""
PNG_COMPRESS_LEVEL = 1  # lossless either way; level 1 is ~5x faster to write than 6


def uav_clearance(env, position: np.ndarray, radius: float = CLEARANCE_RADIUS_M) -> float:
    """Metres between the UAV's collision sphere at ``position`` and the nearest static
    scene body (buildings, trees, poles, vehicles, ...; not pedestrians), inf if none within
    ``radius``. Moves the UAV body there; the env re-places it before the next substep."""
    env.uav.place(position)
    lo = [float(position[i] - radius) for i in range(3)]
    hi = [float(position[i] + radius) for i in range(3)]
    near = pb.getOverlappingObjects(lo, hi, physicsClientId=env.client) or ()
    static = env.world.scene.bodies
    best = math.inf
    for body in {b for b, _ in near}:
        if body == env.uav.body or body not in static:
            continue
        points = pb.getClosestPoints(env.uav.body, body, radius, physicsClientId=env.client)
        for p in points or ():
            best = min(best, max(float(p[8]), 0.0))
    return best


def pedestrians_in_view(env, pose: np.ndarray) -> int:
    """Other pedestrians whose projected body lies inside the image (not the target)."""
    from cosfly_sim.visibility import project_box

    count = 0
    w, h = env.intrinsics.width, env.intrinsics.height
    for ped in env.distractors:
        uv, depth = env.camera.project(pose, ped.silhouette())
        in_view, _ = project_box(uv, depth, w, h)
        if in_view:
            count += 1
    return count


def _frame_problems(record, render: bool) -> list[str]:
    """The target-validity check behind n_bad: why this frame's truth cannot be used."""
    t = record.truth
    problems = []
    if not np.all(np.isfinite(record.uav_pose)):
        problems.append("non-finite UAV pose")
    if not np.all(np.isfinite(t.target_pose)):
        problems.append("non-finite target pose")
    if not np.all(np.isfinite(t.bbox)):
        problems.append("non-finite box")
    elif t.in_view and not (t.bbox[2] > t.bbox[0] and t.bbox[3] > t.bbox[1]):
        problems.append("in view with an empty box")
    if t.visible and not math.isfinite(t.distance):
        problems.append("visible at a non-finite distance")
    if render and (record.image is None or record.image.shape != (360, 640, 3)):
        problems.append("missing or malformed image")
    return problems


def frame_info(
    rec, clearance: float = math.inf, pedestrians: int = -1, image: str = ""
) -> FrameInfo:
    """A FrameRecord (cosfly_sim.env) as the stored FrameInfo."""
    t = rec.truth
    return FrameInfo(
        frame=rec.frame, stamp=rec.stamp,
        uav_pose=[float(v) for v in rec.uav_pose],
        visible=bool(t.visible), in_view=bool(t.in_view),
        vis_frac=float(t.vis_frac), distance=float(t.distance),
        bbox=[float(v) for v in t.bbox],
        target_pose=[float(v) for v in t.target_pose],
        rays=[asdict(r) for r in t.rays],
        clearance=clearance, pedestrians_in_view=pedestrians, image=image,
    )  # fmt: skip


def rollout(env, spec, out_dir: Path, render: bool = True) -> TrajectoryRecord:
    """Fly the expert through ``spec`` and write ``out_dir`` (frames + trajectory.json)."""
    start = time.perf_counter()
    if out_dir.exists():
        shutil.rmtree(out_dir)  # an unfinished earlier attempt
    frames_dir = out_dir / FRAMES_DIR
    frames_dir.mkdir(parents=True)
    infos: list[FrameInfo] = []
    bad: list[int] = []
    chunks: list[list[list[float]]] = []

    def keep(records, count_pedestrians: bool) -> None:
        for i, rec in enumerate(records):
            if _frame_problems(rec, render):
                bad.append(rec.frame)
            image = ""
            if render and rec.image is not None:
                image = f"{FRAMES_DIR}/{frame_name(rec.frame)}"
                Image.fromarray(rec.image).save(out_dir / image, compress_level=PNG_COMPRESS_LEVEL)
            peds = (pedestrians_in_view(env, rec.uav_pose)
                    if count_pedestrians and i == len(records) - 1 else -1)  # fmt: skip
            infos.append(frame_info(rec, pedestrians=peds, image=image))

    keep(env.reset(spec), True)
    while not env.done:
        chunk = np.asarray(env.expert_chunk(), np.float64)
        chunks.append(chunk.tolist())
        result = env.step(chunk[0])
        keep(result.frames, not result.collision)
    # Clearance after the rollout: static geometry only, so the order does not matter.
    for info in infos:
        info.clearance = uav_clearance(env, np.asarray(info.uav_pose[:3]))
    record = TrajectoryRecord(
        trajectory_id=spec.episode_id,
        spec=spec.to_dict(),
        prompt=spec.prompt,
        map_family=spec.map_family,
        frames=infos,
        expert_chunks=chunks,
        collided=bool(env.collided_with),
        collided_with=env.collided_with,
        n_bad=len(bad),
        bad_frames=bad,
        seconds=time.perf_counter() - start,
    )
    record.save(out_dir)
    return record


# -- parallel driver -----------------------------------------------------------------------
_ENV = None


def _worker_init(render: bool, seed_offset: int) -> None:
    global _ENV
    import torch

    torch.set_num_threads(1)
    from cosfly_sim.env import TrackingEnv

    _ENV = TrackingEnv(render=render, seed_offset=seed_offset)


def _worker_run(job: tuple[dict, str, bool]) -> dict:
    spec_dict, out_dir, render = job
    from cosfly_sim.episode import EpisodeSpec

    spec = EpisodeSpec.from_dict(spec_dict)
    try:
        record = rollout(_ENV, spec, Path(out_dir), render)
    except Exception as exc:  # one broken episode must not end the whole run
        return {"id": spec.episode_id, "error": f"{type(exc).__name__}: {exc}"}
    return {
        "id": record.trajectory_id, "frames": len(record.frames), "seconds": record.seconds,
        "collided": record.collided, "n_bad": record.n_bad, "error": "",
    }  # fmt: skip


def trajectory_dir(root: Path, episode_id: str) -> Path:
    return Path(root) / "trajectories" / episode_id


def generate_trajectories(
    specs: list,
    root: Path,
    workers: int = 2,
    render: bool = True,
    seed_offset: int = 0,
    progress: bool = True,
) -> dict:
    """Roll out every spec not yet finished under ``root``; returns a summary dict with the
    per-run frames/s and the failures (each naming the episode)."""
    from tqdm import tqdm

    root = Path(root)
    todo = [s for s in specs if not (trajectory_dir(root, s.episode_id) / RECORD_FILE).is_file()]
    skipped = len(specs) - len(todo)
    if skipped:
        log.info("data: %d of %d trajectories already done, skipping them", skipped, len(specs))
    jobs = [(s.to_dict(), str(trajectory_dir(root, s.episode_id)), render) for s in todo]
    results, start = [], time.perf_counter()
    bar = tqdm(total=len(jobs), desc="expert rollouts", unit="traj", disable=not progress)
    if workers <= 1 or len(jobs) <= 1:
        _worker_init(render, seed_offset)
        for job in jobs:
            results.append(_worker_run(job))
            bar.update()
    else:
        ctx = mp.get_context("spawn")  # fresh interpreters: PyBullet clients do not fork well
        with ctx.Pool(min(workers, len(jobs)), _worker_init, (render, seed_offset)) as pool:
            for res in pool.imap_unordered(_worker_run, jobs):
                results.append(res)
                bar.update()
    bar.close()
    wall = time.perf_counter() - start
    errors = [f"{r['id']}: {r['error']}" for r in results if r["error"]]
    for e in errors:
        log.error("data: rollout failed: %s", e)
    frames = sum(r.get("frames", 0) for r in results)
    return {
        "requested": len(specs), "skipped_done": skipped, "generated": len(results) - len(errors),
        "failed": errors, "frames": frames, "wall_s": wall,
        "frames_per_s": frames / wall if wall > 0 and frames else 0.0,
    }  # fmt: skip
