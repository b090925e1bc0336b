#!/usr/bin/env python3
"""Training-pipeline speed on this machine: data generation frames/s, training samples/s
per stage, peak memory.

1. Rolls the expert through ``--episodes`` short train-style episodes (``--frames`` each,
   rendered, lossless PNGs, truth, rays, clearance) with ``--workers`` processes and builds
   the JSONL samples: frames/s end to end.
2. Runs every training stage (cpt, sft-warmup, sft-natural, sft-hard, cot) for ``--steps``
   steps at global batch ``--batch`` with the ``--model`` preset (default: the shipped
   TinyVL config) and reads the per-step samples/s from the loss logs (median, the first
   step excluded: it pays one-off costs).
3. Peak resident memory of this process (the trainer) and of the rollout workers.

    python bench/train_speed.py            # human-readable
    python bench/train_speed.py --json     # one JSON object on stdout
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--frames", type=int, default=60, help="planned frames per episode")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--model", default="default", help="default | tiny | paper")
    parser.add_argument("--threads", type=int, default=2, help="torch threads for training")
    args = parser.parse_args()

    from cosfly_policy.training.datagen import generate_trajectories
    from cosfly_policy.training.samples import build_samples
    from cosfly_policy.training.stages import STAGE_CONFIGS, STAGES
    from cosfly_policy.training.trainer import run_stage
    from cosfly_sim.env import TrackingEnv
    from cosfly_sim.generation import sample_spec

    torch.set_num_threads(args.threads)
    work = Path(tempfile.mkdtemp(prefix="cosfly-train-speed-"))
    env = TrackingEnv(render=False)
    specs = [sample_spec(env, "train", "downtown", 1, s, planned_frames=args.frames)
             for s in range(args.episodes)]  # fmt: skip
    env.close()
    start = time.perf_counter()
    summary = generate_trajectories(specs, work / "data", args.workers, progress=not args.json)
    counts = build_samples(work / "data")
    data_wall = time.perf_counter() - start
    png_bytes = sum(p.stat().st_size for p in (work / "data").rglob("*.png"))
    worker_peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024

    stages = {}
    for stage in STAGES:
        cfg = STAGE_CONFIGS[stage](data_dir=str(work / "data"), out_dir=str(work / "runs"))
        cfg.model, cfg.steps, cfg.batch_size, cfg.warmup_steps = (
            args.model,
            args.steps,
            args.batch,
            1,
        )
        t0 = time.perf_counter()
        run_stage(stage, cfg, progress=not args.json)
        rows = [
            json.loads(x) for x in (work / "runs" / stage / "loss.jsonl").read_text().splitlines()
        ]
        rates = [r["samples_per_s"] for r in rows[1:]] or [rows[0]["samples_per_s"]]
        stages[stage] = {"samples_per_s": round(statistics.median(rates), 2),
                         "wall_s": round(time.perf_counter() - t0, 2)}  # fmt: skip

    stages["cached"] = cached_speed(work, args)
    natural = stages["sft-natural"]["samples_per_s"]
    stages["cached"]["vs_sft_natural"] = round(stages["cached"]["samples_per_s"] / natural, 2)

    result = {
        "machine_cores": torch.get_num_threads() if args.threads <= 0 else args.threads,
        "data": {
            "episodes": args.episodes,
            "frames": summary["frames"],
            "workers": args.workers,
            "rollout_frames_per_s": round(summary["frames_per_s"], 2),
            "end_to_end_frames_per_s": round(summary["frames"] / data_wall, 2),
            "png_kb_per_frame": round(png_bytes / 1024 / max(1, summary["frames"]), 1),
            "sft_samples": counts.get("sft_samples", 0),
            "cpt_samples": counts.get("cpt_samples", 0),
            "cot_samples": counts.get("cot_samples", 0),
        },  # fmt: skip
        "training": {"model": args.model, "batch": args.batch, "steps": args.steps, **stages},
        "peak_rss_mb": {
            "trainer": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "rollout_worker": round(worker_peak_mb, 1),
        },
        "work_dir": str(work),
    }
    if args.json:
        print(json.dumps(result))
    else:
        print(json.dumps(result, indent=2))
    return 0


def cached_speed(work: Path, args) -> dict:
    """The DAgger trainer (training/dagger.py) on the same windows, processed once into
    the memory-mapped sample cache: what a step costs without decoding or processing."""
    from cosfly_policy.models.cosfly_vla.configuration import CosFlyVLAConfig
    from cosfly_policy.models.cosfly_vla.modeling import CosFlyVLA
    from cosfly_policy.training.dagger import (
        DaggerConfig,
        SampleCache,
        to_cached,
        train_round,
        write_shard,
    )
    from cosfly_policy.training.dataset import SampleDataset

    config = CosFlyVLAConfig.tiny() if args.model == "tiny" else CosFlyVLAConfig()
    data = SampleDataset(work / "data", [work / "data" / "samples" / "sft.jsonl"], "track", config)
    n = min(len(data), 64)
    t0 = time.perf_counter()
    inputs, targets, _ = data.load(range(n))
    samples = []
    for i in range(n):
        one = type(inputs)(inputs.frames[i : i + 1], inputs.crop[i : i + 1],
                           inputs.crop_box[i : i + 1], inputs.state[i : i + 1],
                           inputs.state_text[i : i + 1], inputs.prompt[i : i + 1])  # fmt: skip
        tgt = type(targets)(targets.chunk[i : i + 1], targets.box[i : i + 1],
                            targets.box_valid[i : i + 1], targets.visible[i : i + 1],
                            targets.weight[i : i + 1])  # fmt: skip
        samples.append(to_cached(one, tgt))
    write_shard(work / "cache" / "round-0" / "shard-000", samples, list(inputs.prompt))
    build_s = time.perf_counter() - t0
    cache = SampleCache(work / "cache")
    cfg = DaggerConfig(steps_per_round=args.steps + 1, batch_size=args.batch)
    model = CosFlyVLA(config)
    t0 = time.perf_counter()
    warm = DaggerConfig(steps_per_round=1, batch_size=args.batch)
    train_round(model, cache, warm, 0)  # one-off costs
    t0 = time.perf_counter()
    train_round(model, cache, cfg, 1)
    wall = time.perf_counter() - t0
    return {
        "samples_per_s": round(cfg.steps_per_round * args.batch / wall, 2),
        "wall_s": round(wall, 2),
        "cache_build_s_per_sample": round(build_s / n, 4),
        "trains": "the whole model (sft-natural adapts only the top blocks and heads)",
    }


if __name__ == "__main__":
    sys.exit(main())
