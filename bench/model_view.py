#!/usr/bin/env python3
"""What rendering only the model's inputs saves, and what it changes.

Flies evenly spaced episodes of seen-test and unseen-test with the privileged expert (it
reads no pixels, so every runner visits the same states) in lockstep on one runner per view:
the camera's 640x360 frames (what the ROS graph publishes) and model views
(``ClosedLoopRunner(view=...)``: each frame rendered at the view size, plus the 96 px crop
rendered on its own). Per decision step it times the env step (physics, rays and the five
frames) and the crop, and compares what CosFly-VLA's ``process_window`` makes of each: the
frames (mean absolute difference, 0-1), the crop (identical, or the fraction of its values
more than one grey level off: the rasteriser's ties on triangle edges), the state rows, and
the scene cues the prior reads off the newest frame.

    python bench/model_view.py [--episodes 4] [--json]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

VIEWS = {"640x360 (camera)": None, "320x180": (320, 180), "160x90": (160, 90)}


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--episodes", type=int, default=4, help="per split (default 4)")
    parser.add_argument("--json", action="store_true", help="one JSON object on stdout")
    args = parser.parse_args()

    from cosfly_policy.models.cosfly_vla.configuration import ProcessingConfig
    from cosfly_policy.models.cosfly_vla.processing import process_window
    from cosfly_policy.policies import make_policy, scene_cues
    from cosfly_policy.runner import ClosedLoopRunner, evenly_spaced
    from cosfly_sim.suites import load_suite

    cfg = ProcessingConfig()
    runners = {name: ClosedLoopRunner(privileged=True, view=v) for name, v in VIEWS.items()}
    live_name = next(iter(VIEWS))
    step_ms = {name: [] for name in VIEWS}
    crop_ms = {name: [] for name in VIEWS}
    match = {name: {"frames_abs": [], "crop_levels": [], "state_equal": [], "sky": [],
                    "asphalt": []} for name in VIEWS}  # fmt: skip
    specs = [s for suite in ("seen-test", "unseen-test")
             for s in evenly_spaced(load_suite(suite).episodes, args.episodes)]  # fmt: skip
    expert = make_policy("expert")

    def compare(windows):
        live = process_window(windows[live_name], cfg)
        live_frame = windows[live_name].frames[-1]
        for name, window in windows.items():
            inputs = process_window(window, cfg)
            m = match[name]
            m["frames_abs"].append(float((inputs.frames - live.frames).abs().mean()))
            m["crop_levels"].append(
                float(((inputs.crop - live.crop).abs() > 1.5 / 255).float().mean())
            )
            m["state_equal"].append(bool((inputs.state == live.state).all()))
            sky = np.subtract(scene_cues.skyline_openness(window.frames[-1]),
                              scene_cues.skyline_openness(live_frame))  # fmt: skip
            m["sky"].append(float(np.abs(sky).max()))
            m["asphalt"].append(float((scene_cues.asphalt_mask(window.frames[-1])
                                       == scene_cues.asphalt_mask(live_frame)).mean()))  # fmt: skip

    try:
        for i, spec in enumerate(specs):
            windows = {name: r.start(spec) for name, r in runners.items()}
            while True:
                compare(windows)
                chunk = expert.predict(windows[live_name]).chunk
                for name, runner in runners.items():
                    t0 = time.perf_counter()
                    runner.act(chunk)
                    step_ms[name].append((time.perf_counter() - t0) * 1e3)
                if runners[live_name].done:
                    break
                for name, runner in runners.items():
                    t0 = time.perf_counter()
                    windows[name] = runner.window()
                    crop_ms[name].append((time.perf_counter() - t0) * 1e3)
            if not args.json:
                print(f"[{i + 1}/{len(specs)}] {spec.episode_id}", flush=True)
    finally:
        for runner in runners.values():
            runner.close()

    live_step = float(np.median(step_ms[live_name]))
    rows = {}
    for name in VIEWS:
        m = match[name]
        per_decision = float(np.median(step_ms[name]) + np.median(crop_ms[name]))
        rows[name] = {
            "env_step_ms_p50": round(float(np.median(step_ms[name])), 1),
            "window_ms_p50": round(float(np.median(crop_ms[name])), 1),
            "frames_per_s": round(5000.0 / per_decision, 1),
            "speedup": round((live_step + float(np.median(crop_ms[live_name]))) / per_decision, 2),
            "frames_mean_abs": round(float(np.mean(m["frames_abs"])), 4),
            "crop_identical": round(float(np.mean(np.array(m["crop_levels"]) == 0.0)), 3),
            "crop_values_off_max": float(np.max(m["crop_levels"])),
            "state_identical": round(float(np.mean(m["state_equal"])), 3),
            "skyline_max_abs_p95": round(float(np.percentile(m["sky"], 95)), 3),
            "asphalt_agreement": round(float(np.mean(m["asphalt"])), 3),
        }
    out = {"episodes": [s.episode_id for s in specs], "decisions": len(match[live_name]["sky"]),
           "views": rows}  # fmt: skip
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"{out['decisions']} decisions of {len(specs)} episodes")
        for name, r in rows.items():
            print(f"{name:18s} " + " ".join(f"{k}={v}" for k, v in r.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
