"""Simulator speed: render time, step time, real-time factor, overhead, ray throughput.

  python bench/sim_speed.py [--json] [--steps N] [--suite seen-test] [--episode ID]

Flies the expert in lockstep through one episode of a shipped suite with rendering on and
times the pieces (wall clock, one process, one core):
- render_ms: mean ms per 640x360 TinyRenderer frame;
- step_ms: mean ms per decision step with rendering off (dynamics at 0.1 s substeps,
  collision checks, pedestrians, five-ray truth for 5 frames);
- realtime_factor: sim seconds / wall seconds of the rendered env.step calls (the expert's
  planning is the policy's time in lockstep and is reported apart as expert_ms);
- overhead_ratio: wall time of the rendered env.step calls / their pure render time
  (goal <= 1.25);
- rays_per_s: five-ray visibility tests per second, counted in rays.

Wall-clock figures suffer when the machine is shared; the *_cpu twins use this process's
CPU time instead (what the sim would get from a free core).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--suite", default="seen-test")
    parser.add_argument("--episode", default="", help="episode id (default: the suite's first)")
    parser.add_argument(
        "--steps", type=int, default=35, help="decision steps to fly (default: a whole episode)"
    )
    args = parser.parse_args()

    from cosfly_sim.env import TrackingEnv
    from cosfly_sim.limits import STEP_DT
    from cosfly_sim.suites import load_suite
    from cosfly_sim.visibility import cast_rays

    from cosfly_sim import camera as camera_mod

    suite = load_suite(args.suite)
    spec = suite.get(args.episode) if args.episode else suite.episodes[0]

    # Time every render call made inside env.step.
    render_times: list[float] = []
    render_cpu: list[float] = []
    original = camera_mod.Camera.render

    def timed_render(self, pose):
        t0, c0 = time.perf_counter(), time.process_time()
        out = original(self, pose)
        render_times.append(time.perf_counter() - t0)
        render_cpu.append(time.process_time() - c0)
        return out

    camera_mod.Camera.render = timed_render

    env = TrackingEnv(render=True)
    env.reset(spec)
    render_times.clear()
    render_cpu.clear()
    step_wall, step_cpu, expert_wall, sim_seconds = 0.0, 0.0, 0.0, 0.0
    steps = 0
    while not env.done and steps < args.steps:
        t0 = time.perf_counter()
        delta = env.expert_chunk()[0]
        t1, c1 = time.perf_counter(), time.process_time()
        result = env.step(delta)
        t2, c2 = time.perf_counter(), time.process_time()
        expert_wall += t1 - t0
        step_wall += t2 - t1
        step_cpu += c2 - c1
        sim_seconds += len(result.frames) * STEP_DT / 5
        steps += 1
    render_total = sum(render_times)

    # The same steps without rendering.
    headless = TrackingEnv(render=False)
    headless.reset(spec)
    plain, plain_cpu = [], []
    n = 0
    while not headless.done and n < args.steps:
        delta = headless.expert_chunk()[0]
        t0, c0 = time.perf_counter(), time.process_time()
        headless.step(delta)
        plain.append(time.perf_counter() - t0)
        plain_cpu.append(time.process_time() - c0)
        n += 1

    # Ray throughput of the visibility test itself.
    pose = env.uav_pose
    points = env.target.key_points(pose[:3])
    reps = 400
    t0 = time.perf_counter()
    for _ in range(reps):
        cast_rays(env.client, pose[:3], points, env._describe)
    rays_per_s = reps * 5 / (time.perf_counter() - t0)

    figures = {
        "render_ms": round(1000 * render_total / max(len(render_times), 1), 2),
        "step_ms": round(1000 * float(np.mean(plain)), 2),
        "realtime_factor": round(sim_seconds / step_wall, 2),
        "overhead_ratio": round(step_wall / render_total, 3),
        "rays_per_s": round(rays_per_s, 0),
        "expert_ms": round(1000 * expert_wall / max(steps, 1), 2),
        "render_cpu_ms": round(1000 * sum(render_cpu) / max(len(render_cpu), 1), 2),
        "step_cpu_ms": round(1000 * float(np.mean(plain_cpu)), 2),
        "realtime_factor_cpu": round(sim_seconds / max(step_cpu, 1e-9), 2),
        "overhead_ratio_cpu": round(step_cpu / max(sum(render_cpu), 1e-9), 3),
        "frames_rendered": len(render_times),
        "episode": spec.episode_id,
        "steps": steps,
    }
    env.close()
    headless.close()
    if args.json:
        print(json.dumps(figures))
    else:
        for k, v in figures.items():
            print(f"{k:16s} {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
