"""How well a checkpoint's action expert fits its cached action labels (a diagnostic).

For a prior-residual checkpoint the label is the teacher's chunk minus the prior's, in the
model's units; the question each DAgger round has to answer before it is flown is whether
the flow expert answers it as a function of the observation (R^2 above 0) or only its
marginal (spread near zero, R^2 about 0). Reports, for the first step of the chunk, per
axis (forward, left, up in m, yaw in degrees; the heading frame): the label's and the prediction's
standard deviation, R^2, and, where the label moves sideways by more than ``--side-m``, how
often the prediction moves to the same side. ``--by-family SUITE`` adds each map family's
report, with a table of the whole chunk's sideways move, label against answer, in 3 m
steps.

    python bench/residual_fit.py --checkpoint runs/dagger-v8/round-2/checkpoint \\
        --cache runs/dagger-v8 --samples 512 --json

The samples are drawn (seeded) from every shard of the cache; when the checkpoint was
trained on that cache this is an in-sample fit, which says whether the labels were learnt
at all, not whether they generalise. The labels are the cache's stored ones, so the
checkpoint should share the run's parameterisation (heading frame, prior); an ablation
retrained with other settings reads its labels through ``SampleCache(model_config=...)``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from cosfly_policy.models.cosfly_vla.checkpoint import load_checkpoint
from cosfly_policy.training.dagger import SampleCache
from cosfly_policy.training.expert_fit import AXES, fit_report


def move_table(moves: np.ndarray, step_m: float = 3.0) -> dict[str, dict[str, int]]:
    """How often a label's whole sideways move (its chunk's sum, m) rounded to ``step_m``
    met each answer's, as {"label m": {"answer m": count}}."""
    rounded = (np.round(moves / step_m) * step_m).astype(int)
    table: dict[str, dict[str, int]] = {}
    for label, answer in rounded:
        row = table.setdefault(f"{label:+d}", {})
        row[f"{answer:+d}"] = row.get(f"{answer:+d}", 0) + 1
    return table


def family_of_rows(cache: SampleCache, rows: np.ndarray, suite: str) -> np.ndarray:
    """The map family of each sampled row's episode (its shard's name ends in the id)."""
    from cosfly_sim.suites import load_suite

    family = {e.episode_id: e.map_family for e in load_suite(suite).episodes}
    shard_family = []
    for path in cache.paths:
        episode = next((eid for eid in family if path.name.endswith(eid)), None)
        if episode is None:
            raise SystemExit(f"{path}: no episode of suite {suite}")
        shard_family.append(family[episode])
    return np.asarray([shard_family[cache.index[int(r)][0]] for r in rows])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", required=True, help="checkpoint directory")
    p.add_argument("--cache", required=True, help="DAgger run folder(s), comma-separated")
    p.add_argument("--samples", type=int, default=512, help="decisions drawn from the cache")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--side-m", type=float, default=0.5,
                   help="a label moves sideways when its first step does by more than this")  # fmt: skip
    p.add_argument("--flow-source", choices=("mean", "noise"), default=None,
                   help="integrate the flow from x0 = 0 or from noise (default: the checkpoint's)")  # fmt: skip
    p.add_argument("--flow-steps", type=int, default=0,
                   help="Euler steps of the flow expert (default 0: the checkpoint's own)")  # fmt: skip
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--by-family", default="",
                   help="also report each map family of this suite's episodes (the shards' "
                   "episode ids), e.g. unseen-val")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    args = p.parse_args(argv)

    torch.set_num_threads(1)
    model = load_checkpoint(args.checkpoint).eval()
    if model.config.processing.prior == "none":
        print("this checkpoint predicts whole chunks, not residuals over a prior", file=sys.stderr)
    cache = SampleCache([Path(c) for c in args.cache.split(",")],
                        scene_inputs=model.config.processing.scene_inputs)  # fmt: skip
    if len(cache) == 0:
        print(f"no cached decisions under {args.cache}", file=sys.stderr)
        return 2
    rows = np.random.default_rng(args.seed).permutation(len(cache))[: args.samples]
    flow_source = args.flow_source or model.metadata.get("flow_source", "noise")
    # as the policy serves it: the checkpoint's own step count unless told
    steps = args.flow_steps or model.metadata.get(
        "flow_steps", model.config.action_expert.flow_steps
    )
    gen = torch.Generator().manual_seed(args.seed)
    preds, labels, moves = [], [], []  # moves: (label, answer) sideways sums over the chunk
    with torch.no_grad():
        for start in range(0, len(rows), args.batch):
            inputs, targets = cache.batch([int(r) for r in rows[start : start + args.batch]])
            x0 = model.flow_start(len(targets.chunk), flow_source)
            out = model.sample(inputs, steps=steps, x0=x0, generator=gen)
            preds.append(out.chunk[:, 0].numpy())
            labels.append(targets.chunk[:, 0].numpy())
            moves.append(torch.stack([targets.chunk[:, :, 1].sum(1), out.chunk[:, :, 1].sum(1)], 1))
    # The cache holds labels in the unscaled model units; a checkpoint trained with
    # --label-scale predicts them multiplied, and its normaliser's scales are divided to
    # match, so both go to metres (degrees for yaw) through those scales.
    label_scale = float(model.metadata.get("label_scale", 1.0))
    scales = np.asarray(model.normaliser.scales, np.float64)
    labels, preds = np.concatenate(labels) * label_scale, np.concatenate(preds)
    report = fit_report(preds, labels, scales, args.side_m)
    report.update(checkpoint=args.checkpoint, cache=args.cache, samples=int(len(rows)),
                  flow_source=flow_source, flow_steps=int(steps))  # fmt: skip
    if args.by_family:
        families = family_of_rows(cache, rows, args.by_family)
        moves = torch.cat(moves).numpy() * scales[1] * np.array([label_scale, 1.0])  # m
        report["families"] = {}
        for name in sorted(set(families)):
            mine = families == name
            part = fit_report(preds[mine], labels[mine], scales, args.side_m)
            part["sideways_moves"] = move_table(moves[mine])
            report["families"][name] = part
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        for axis in AXES:
            r = report[axis]
            print(f"{axis:8s} label std {r['label_std']:.3f}  pred std {r['pred_std']:.3f}  "
                  f"R^2 {r['r2']:+.2f}")  # fmt: skip
        print(
            f"same side on {report['sideways_labels']} sideways labels: {report['same_side']:.0%}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
