#!/usr/bin/env python3
"""What the open-street cues (policies/scene_cues.py) add to one decision of the prior.

Renders the first frame of one suburb and one downtown episode (real PyBullet frames), then
times ``road_side`` + ``skyline_openness`` on them, which is what ``PursuitPrior`` adds
to every decision on top of v4's pixel-free prior.

    python bench/scene_cues_latency.py [--repeats 200] [--json]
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
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--json", action="store_true", help="one JSON object on stdout")
    args = parser.parse_args()

    from cosfly_policy.policies import scene_cues
    from cosfly_sim.env import TrackingEnv
    from cosfly_sim.suites import load_suite

    frames = []
    env = TrackingEnv(render=True)
    try:
        for suite, family in (("unseen-val", "suburb"), ("train", "downtown")):
            spec = next(s for s in load_suite(suite).episodes if s.map_family == family)
            frame = env.reset(spec)[-1]
            route = np.asarray(spec.route)
            frames.append((frame.image, frame.uav_pose, frame.truth.target_pose[:2],
                           route[1] - route[0]))  # fmt: skip
    finally:
        env.close()
    times = []
    for i in range(args.repeats):
        image, pose, target, direction = frames[i % len(frames)]
        t0 = time.perf_counter()
        scene_cues.road_side(image, pose, np.asarray(target), direction)
        scene_cues.skyline_openness(image)
        times.append(1000 * (time.perf_counter() - t0))
    result = {
        "repeats": args.repeats,
        "mean_ms": float(np.mean(times)),
        "p95_ms": float(np.percentile(times, 95)),
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(f"scene cues: mean {result['mean_ms']:.2f} ms, p95 {result['p95_ms']:.2f} ms "
              f"over {args.repeats} decisions")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
