#!/usr/bin/env python3
"""Decision latency of the default CosFly-VLA policy (TinyVL, 8 Euler steps) on this CPU.

Times ``CosFlyVLAPolicy.predict`` on a synthetic 640x360 window: processing (the wire ->
model conversion), one backbone pass, the connectors and heads and the 8-step flow
sampler, i.e. one whole decision. Goal (DESIGN.md section 7): p95 <= 50 ms on a 2-core
machine. ``node_p95_ms`` (image publish -> TrackerOutput through the ROS tracker node, the
same policy in a real ``ros2 run cosfly_policy tracker`` process) comes from
bench/tracker_node_latency.py; ``--node-steps 0`` skips it (it is null then, and for the
paper/tiny configs, which the node cannot build without a checkpoint).

    python bench/policy_latency.py            # human-readable
    python bench/policy_latency.py --json     # one JSON object on stdout
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import torch
from cosfly_policy.interface import Window
from cosfly_policy.models.cosfly_vla.configuration import CosFlyVLAConfig
from cosfly_policy.models.cosfly_vla.processing import process_window
from cosfly_policy.policies.cosfly_vla_policy import CosFlyVLAPolicy
from cosfly_sim.limits import HISTORY_FRAMES, IMAGE_HEIGHT, IMAGE_WIDTH
from tqdm import tqdm


def synthetic_window(seed: int) -> Window:
    rng = np.random.default_rng(seed)
    k = HISTORY_FRAMES
    frames = rng.integers(0, 256, (k, IMAGE_HEIGHT, IMAGE_WIDTH, 3), dtype=np.uint8)
    poses = np.stack([np.arange(k) * 0.8, np.zeros(k), np.full(k, 20.0), np.zeros(k)], 1)
    boxes = np.tile([480.0, 400.0, 495.0, 460.0], (k - 1, 1))
    prompt = "Track the pedestrian in the red jacket and dark trousers."
    return Window(frames, prompt, poses, boxes, np.ones(k - 1, bool))


def percentiles(samples: list[float]) -> dict[str, float]:
    a = np.asarray(samples)
    return {"p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)),
            "mean": float(a.mean()), "max": float(a.max())}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--iters", type=int, default=100, help="timed decisions (default 100)")
    ap.add_argument("--warmup", type=int, default=10, help="untimed decisions first")
    ap.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    ap.add_argument("--config", choices=["default", "paper", "tiny"], default="default")
    ap.add_argument("--checkpoint", default=None, help="time a checkpoint instead")
    ap.add_argument("--think", action="store_true", help="also generate a think block")
    ap.add_argument(
        "--node-steps",
        type=int,
        default=30,
        help="decisions timed through the ROS tracker node (0: skip)",
    )
    ap.add_argument(
        "--qwen-repeats",
        type=int,
        default=20,
        help="decisions of the tiny random Qwen3.5 path to time (0: skip)",
    )
    args = ap.parse_args(argv)

    torch.set_num_threads(args.threads)
    config = {"default": CosFlyVLAConfig, "paper": CosFlyVLAConfig.paper,
              "tiny": CosFlyVLAConfig.tiny}[args.config]()  # fmt: skip
    policy = CosFlyVLAPolicy(
        checkpoint=args.checkpoint, config=None if args.checkpoint else config, think=args.think
    )
    model = policy.model
    window = synthetic_window(0)
    for _ in range(args.warmup):
        policy.predict(window)

    total, proc, backbone, expert = [], [], [], []
    for _ in tqdm(range(args.iters), desc="decisions", disable=args.json, file=sys.stderr):
        t0 = time.perf_counter()
        policy.predict(window)
        total.append((time.perf_counter() - t0) * 1000)
    with torch.no_grad():  # the parts, for the report
        for _ in range(max(10, args.iters // 4)):
            t0 = time.perf_counter()
            inputs = process_window(window, model.config.processing, model.config.scales)
            t1 = time.perf_counter()
            binputs = model.backbone_inputs(inputs)
            z, _ = model.encode(binputs)
            t2 = time.perf_counter()
            model.action_expert.sample(
                z["act"], policy.flow_steps, direct=model.direct_inputs(binputs)
            )
            t3 = time.perf_counter()
            proc.append((t1 - t0) * 1000)
            backbone.append((t2 - t1) * 1000)
            expert.append((t3 - t2) * 1000)

    node = None
    if args.node_steps > 0 and (args.checkpoint or args.config == "default") and not args.think:
        from tracker_node_latency import measure  # bench/ is on sys.path as the script's dir

        node = measure("cosfly-vla", args.checkpoint or "random", steps=args.node_steps)

    qwen = None
    if args.qwen_repeats > 0:
        from cosfly_policy.models.cosfly_vla.qwen_tiny import time_tiny_qwen

        qwen = time_tiny_qwen(args.qwen_repeats)

    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    stats = percentiles(total)
    result = {
        "p50_ms": round(stats["p50"], 2),
        "p95_ms": round(stats["p95"], 2),
        "mean_ms": round(stats["mean"], 2),
        "max_ms": round(stats["max"], 2),
        "node_p95_ms": node["node_p95_ms"] if node else None,
        "node_p50_ms": node["node_p50_ms"] if node else None,
        "node_overhead_p95_ms": node["node_overhead_p95_ms"] if node else None,
        "node_holds": node["holds"] if node else None,
        "params": count(model),
        "params_by_part": {name: count(child) for name, child in model.named_children()},
        "parts_p50_ms": {
            "processing": round(percentiles(proc)["p50"], 2),
            "backbone_connectors": round(percentiles(backbone)["p50"], 2),
            "action_expert_8_steps": round(percentiles(expert)["p50"], 2),
        },
        "config": args.config if not args.checkpoint else args.checkpoint,
        "flow_steps": policy.flow_steps,
        "think": args.think,
        "threads": args.threads,
        "iters": args.iters,
        "goal_p95_ms": 50.0,
        "qwen_tiny": qwen,
    }
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key:>16}: {value}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
