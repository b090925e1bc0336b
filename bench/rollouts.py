"""RL rollout throughput: in-process vs Ray with 1 and 2 workers, time per iteration.

  python bench/rollouts.py [--json] [--env sim|toy] [--groups 1] [--k 3]
                           [--planned-frames 15] [--model tiny|default]

Runs one EG-FPO iteration (``groups`` x (K online + 1 expert) rollouts, then the update)
per mode on the same tasks and seeds:
- inprocess: rollouts in this process (no Ray);
- ray_1 / ray_2: a local Ray instance (``ray.init(num_cpus=2)``) with 1 and 2 actors.
Reported: rollouts_per_s per mode (collection only, workers already started and loaded),
iteration_s (collect + update) per mode, worker start-up time per Ray mode, and
ray_overhead = ray_1 collect time / in-process collect time - 1 (serialisation, scheduling
and result transfer; one worker does the same work in both). The simulator mode uses a
random-init CosFly-VLA (weights do not change the cost) on short rendered episodes.
"""

from __future__ import annotations

import argparse
import json
import logging
import tempfile
import time


def sim_specs(suite: str, n: int, planned_frames: int) -> tuple[list, str]:
    try:
        from cosfly_sim.suites import load_suite

        s = load_suite(suite)
        specs = s.split("rl-train") or list(s.episodes)
        return specs[:n], f"suite {suite}"
    except (FileNotFoundError, ValueError) as exc:
        from cosfly_sim.env import TrackingEnv
        from cosfly_sim.generation import sample_spec

        env = TrackingEnv(render=False)
        try:
            specs = [
                sample_spec(env, "test", "downtown", 0, 5 + i, planned_frames) for i in range(n)
            ]
        finally:
            env.close()
        return specs, f"sampled downtown specs (suite {suite!r} unavailable: {exc})"


def run_mode(mode: str, cfg, factory, specs) -> dict:
    from cosfly_policy.rl.actor import trainable_state
    from cosfly_policy.rl.trainer import EGFPOTrainer
    from cosfly_policy.rl.workers import InProcessPool, RayPool

    t0 = time.perf_counter()
    if mode == "inprocess":
        pool = InProcessPool(factory)
    else:
        pool = RayPool(factory, workers=int(mode.split("_")[1]), num_cpus=2)
    try:
        with tempfile.TemporaryDirectory() as out:
            cfg.out_dir = out
            trainer = EGFPOTrainer(cfg, factory, specs, pool, progress=False)
            pool.broadcast(trainable_state(trainer.actor), 0)  # start and load the workers
            startup = time.perf_counter() - t0
            row = trainer.run_iteration()
    finally:
        pool.close()
    return {
        "startup_s": round(startup, 3),
        "collect_s": round(row["collect_s"], 3),
        "iteration_s": round(row["collect_s"] + row["update_s"], 3),
        "rollouts": row["rollouts"],
        "dropped": row["dropped"],
        "rollouts_per_s": round(row["rollouts"] / row["collect_s"], 3),
        "return_mean": row["return_mean"],
    }


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--env", choices=["sim", "toy"], default="sim")
    parser.add_argument("--groups", type=int, default=1)
    parser.add_argument("--k", type=int, default=3)
    parser.add_argument("--planned-frames", type=int, default=15)
    parser.add_argument("--model", choices=["tiny", "default"], default="tiny")
    parser.add_argument("--suite", default="rl")
    parser.add_argument("--toy-step-ms", type=float, default=50.0,
                        help="toy only: simulated env cost per step")  # fmt: skip
    parser.add_argument("--modes", default="inprocess,ray_1,ray_2")
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)

    import torch
    from cosfly_policy.models.cosfly_vla.configuration import CosFlyVLAConfig
    from cosfly_policy.rl.config import RLConfig
    from cosfly_policy.rl.workers import ToyFactory, VLAFactory

    torch.set_num_threads(1)
    cfg = RLConfig(resume=False, iterations=1, groups_per_iteration=args.groups, k=args.k,
                   env=args.env, lr=1e-5)  # fmt: skip
    if args.env == "toy":
        from cosfly_policy.rl.toy import ToySpec

        factory = ToyFactory(step_cost_s=args.toy_step_ms / 1000.0)
        specs, source = [ToySpec(seed=s) for s in range(max(args.groups, 1))], "toy"
    else:
        config = (CosFlyVLAConfig.tiny() if args.model == "tiny" else CosFlyVLAConfig()).to_dict()
        factory = VLAFactory(checkpoint="random", config=config, planned_frames=args.planned_frames)
        specs, source = sim_specs(args.suite, args.groups, args.planned_frames)
    results = {mode: run_mode(mode, cfg, factory, specs) for mode in args.modes.split(",")}
    report = {
        "env": args.env, "model": args.model if args.env == "sim" else "toy-mlp",
        "episodes": source, "groups": args.groups, "k": args.k,
        "planned_frames": args.planned_frames if args.env == "sim" else None,
        "modes": results,
    }  # fmt: skip
    if "inprocess" in results and "ray_1" in results:
        report["ray_overhead"] = round(
            results["ray_1"]["collect_s"] / results["inprocess"]["collect_s"] - 1.0, 3
        )
    if "ray_1" in results and "ray_2" in results:
        report["speedup_2_workers"] = round(
            results["ray_1"]["collect_s"] / results["ray_2"]["collect_s"], 3
        )
    if args.json:
        print(json.dumps(report))
    else:
        for mode, r in results.items():
            print(f"{mode:10s} {r['rollouts_per_s']:7.3f} rollouts/s  iteration {r['iteration_s']:.2f} s"
                  f"  start-up {r['startup_s']:.2f} s  dropped {r['dropped']}")  # fmt: skip
        for key in ("ray_overhead", "speedup_2_workers"):
            if key in report:
                print(f"{key}: {report[key]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
