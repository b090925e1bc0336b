"""Is a DAgger cache's residual label predictable from what the model sees? (a diagnostic)

bench/residual_fit.py asks whether a checkpoint answers its labels; this asks whether the
labels are a function of the inputs at all, with no network: ridge regression from the
cached pixels (the newest frame, grey, pooled to ``--pool`` blocks) and state rows to the
first step's residual, cross-validated with whole episodes held out. It also reports the
share of the label variance between episodes (what a per-episode constant explains), and
the same-side rate on labels that move sideways by more than ``--side-m``.

    python bench/residual_probe.py --cache runs/sides-wide/rounds --json
    python bench/residual_probe.py --cache runs/sides-wide/rounds --checkpoint runs/sides-wide/plain

``--features`` picks the inputs (``grey``: the pooled frame, ``state``: the state rows,
``scene``: the scene readings of processing.scene_inputs), and ``--val`` scores one fit on
all of ``--cache`` against another cache (e.g. one flown on unseen-val) instead of
cross-validating:

    python bench/residual_probe.py --cache runs/ship-v22/collect-0,runs/ship-v22/collect-1 \
        --val runs/v22/val-keep --features state,scene --json

With ``--checkpoint`` the features are instead what that checkpoint's action expert reads:
its meta-query span z_act (the connector's output, mean over the span, and the span
flattened), so the two runs say whether the information survives the backbone.

If held-out R^2 stays near 0 where a checkpoint's in-sample fit does too, the labels'
sideways part is not read off these inputs by a linear map either; a probe well above the
checkpoint says the information is there and the training does not find it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
from cosfly_policy.models.cosfly_vla.checkpoint import read_checkpoint_config
from cosfly_policy.training.dagger import SampleCache
from cosfly_policy.training.expert_fit import r2

AXES = ("forward", "left", "up")


FEATURES = ("grey", "state", "scene")


def features(arrays: dict, pool: int, kinds=("grey", "state")) -> np.ndarray:
    """(N, F): of ``kinds``, the newest frame in grey mean-pooled over pool x pool blocks,
    the flattened state rows, and the scene readings (SampleCache's, from the wire records)."""
    n, parts = len(arrays["chunk"]), []
    if "grey" in kinds:
        frames = arrays["frames"][:, -1].astype(np.float32).mean(axis=1) / 255.0  # (N, H, W)
        h, w = frames.shape[1] // pool * pool, frames.shape[2] // pool * pool
        pooled = frames[:, :h, :w].reshape(n, h // pool, pool, w // pool, pool).mean(axis=(2, 4))
        parts.append(pooled.reshape(n, -1))
    if "state" in kinds:
        parts.append(np.asarray(arrays["state"]).reshape(n, -1))
    if "scene" in kinds:
        parts.append(scene_rows(arrays))
    return np.concatenate(parts, axis=1)


def scene_rows(arrays: dict) -> np.ndarray:
    from cosfly_policy.training.dagger import scene_row

    rows = [scene_row(arrays, j).numpy()[0] for j in range(len(arrays["chunk"]))]
    return np.asarray(rows, np.float32)


def ridge_val(x, y, xv, alpha: float):
    """Predictions on ``xv`` of one ridge fit on all of ``x``."""
    mu, sd = x.mean(0), x.std(0) + 1e-6
    a, b = (x - mu) / sd, (xv - mu) / sd
    ym = y.mean(0)
    w = np.linalg.solve(a.T @ a + alpha * np.eye(a.shape[1]), a.T @ (y - ym))
    return b @ w + ym


def span_features(checkpoint: str, cache: SampleCache, batch: int = 32) -> list[np.ndarray]:
    """Per shard, (N, 2 D + M_a D): the checkpoint's z_act span, mean and flattened."""
    import torch
    from cosfly_policy.models.cosfly_vla.checkpoint import load_checkpoint

    model = load_checkpoint(checkpoint).eval()
    out, start = [], 0
    with torch.no_grad():
        for arrays, _ in cache.shards:
            n, rows = len(arrays["chunk"]), []
            for k in range(0, n, batch):
                inputs, _ = cache.batch(list(range(start + k, start + min(k + batch, n))))
                z, _ = model.encode(model.backbone_inputs(inputs))
                act = z["act"]
                rows.append(torch.cat([act.mean(1), act.flatten(1)], 1).numpy())
            out.append(np.concatenate(rows))
            start += n
    return out


def ridge_cv(x: np.ndarray, y: np.ndarray, groups: np.ndarray, alpha: float, folds: int):
    """Held-out predictions of a ridge fit, whole groups per fold."""
    pred = np.zeros_like(y)
    unique = np.unique(groups)
    for k in range(folds):
        test = np.isin(groups, unique[k::folds])
        mu, sd = x[~test].mean(0), x[~test].std(0) + 1e-6
        a, b = (x[~test] - mu) / sd, (x[test] - mu) / sd
        ym = y[~test].mean(0)
        w = np.linalg.solve(a.T @ a + alpha * np.eye(a.shape[1]), a.T @ (y[~test] - ym))
        pred[test] = b @ w + ym
    return pred


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cache", required=True, help="DAgger run folder(s), comma-separated")
    p.add_argument("--pool", type=int, default=10, help="pixel block size (default 10)")
    p.add_argument("--alphas", default="1,10,100,1000", help="ridge penalties to try")
    p.add_argument("--folds", type=int, default=5)
    p.add_argument("--side-m", type=float, default=2.0)
    p.add_argument("--checkpoint", default="",
                   help="probe this checkpoint's z_act span instead of pixels and state")  # fmt: skip
    p.add_argument("--features", default="grey,state",
                   help=f"comma-separated inputs of the probe, of {', '.join(FEATURES)}")  # fmt: skip
    p.add_argument("--val", default="",
                   help="score one fit on all of --cache against this cache instead of "
                   "cross-validating (not with --checkpoint)")  # fmt: skip
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    args = p.parse_args(argv)
    kinds = [k for k in args.features.split(",") if k]
    if set(kinds) - set(FEATURES) or not kinds:
        p.error(f"--features: expected some of {', '.join(FEATURES)}, got {args.features!r}")
    if args.val and args.checkpoint:
        p.error("--val probes pixels and state, not a checkpoint's span")

    def load(spec: str):
        cache = SampleCache([c for c in spec.split(",") if c])
        spans = span_features(args.checkpoint, cache) if args.checkpoint else None
        xs, ys, groups = [], [], []
        for g, (arrays, _) in enumerate(cache.shards):
            xs.append(spans[g] if spans else features(arrays, args.pool, kinds))
            ys.append(arrays["chunk"][:, 0, :3])
            groups.append(np.full(len(arrays["chunk"]), g))
        return np.concatenate(xs), np.concatenate(ys), np.concatenate(groups)

    x, y, groups = load(args.cache)
    fit_x, fit_y = x, y
    config = read_checkpoint_config(Path(args.cache.split(",")[0]) / "round-init")[0]
    scales = np.asarray(config.scales.as_tuple()[:3], float)  # model units -> m
    report = {"decisions": int(len(y)), "episodes": int(len(np.unique(groups))),
              "features": int(x.shape[1])}  # fmt: skip
    if args.val:  # the scores below are on the other cache, one group per episode there
        x, y, groups = load(args.val)
        report["val"], report["val_decisions"] = args.val, int(len(y))
    best = None
    for alpha in (float(a) for a in args.alphas.split(",")):
        if args.val:
            pred = ridge_val(fit_x, fit_y, x, alpha)
        else:
            pred = ridge_cv(x, y, groups, alpha, args.folds)
        scores = {axis: r2(y[:, k], pred[:, k]) for k, axis in enumerate(AXES)}
        report[f"ridge_alpha_{alpha:g}"] = scores
        if best is None or scores["left"] > best[0]:
            best = (scores["left"], pred)
    episode_means = np.stack([y[groups == g].mean(0) for g in groups])
    report["between_episode_share"] = {axis: r2(y[:, k], episode_means[:, k])
                                       for k, axis in enumerate(AXES)}  # fmt: skip
    lateral_m = y[:, 1] * scales[1]
    sideways = np.abs(lateral_m) > args.side_m
    report["sideways_labels"] = int(sideways.sum())
    report["sideways_left_share"] = float((lateral_m[sideways] > 0).mean()) if sideways.any() else 0
    same = np.sign(best[1][sideways, 1]) == np.sign(y[sideways, 1])
    report["best_ridge_same_side"] = float(same.mean()) if sideways.any() else float("nan")
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        for key, value in report.items():
            print(f"{key}: {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
