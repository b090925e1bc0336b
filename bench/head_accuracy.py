#!/usr/bin/env python3
"""How well a CosFly-VLA checkpoint's box and visibility heads answer cached decisions.

Reads DAgger sample caches (``cosfly-train dagger`` run folders: exactly the tensors the
model consumes, with the newest frame's true box and visibility), answers evenly spaced
decisions with the checkpoint (one backbone pass each, no flow steps), and reports the box
IoU and centre error (pixels of the 640x360 frame) where the target is in the frame, and the
visibility accuracy, and how much of the true centre's spread the predicted centre explains
(R^2 per image axis). Under the predicted-history protocol these boxes are the history the
tracker feeds back, so they are what that protocol's SR rests on.

    python bench/head_accuracy.py --checkpoint DIR --cache runs/union-held [--json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--checkpoint", required=True, help="CosFly-VLA checkpoint directory")
    parser.add_argument("--cache", required=True,
                        help="DAgger run folder(s) with cached decisions, comma-separated")  # fmt: skip
    parser.add_argument("--decisions", type=int, default=0,
                        help="evenly spaced decisions to answer (default 0: all)")  # fmt: skip
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--json", action="store_true", help="one JSON object on stdout")
    args = parser.parse_args()

    import torch
    from cosfly_eval.metrics import box_centre_px, box_iou, centre_error_px
    from cosfly_policy.models.cosfly_vla.checkpoint import load_checkpoint
    from cosfly_policy.training.dagger import SampleCache

    model = load_checkpoint(args.checkpoint).eval()
    cache = SampleCache([Path(p) for p in args.cache.split(",") if p])
    if not len(cache):
        raise SystemExit(f"head_accuracy: no cached decisions under {args.cache}")
    count = len(cache) if args.decisions <= 0 else min(args.decisions, len(cache))
    rows = np.linspace(0, len(cache) - 1, count).round().astype(int).tolist()
    pred_boxes, true_boxes, valid, pred_vis, true_vis = [], [], [], [], []
    with torch.inference_mode():
        for k in range(0, len(rows), args.batch_size):
            inputs, targets = cache.batch(rows[k : k + args.batch_size])
            binputs = model.backbone_inputs(inputs)
            box, visibility = model.answer_heads(model.encode(binputs)[0], binputs)
            pred_boxes.append(box.numpy() * 1000.0)  # b / 1000 -> the 0-1000 grid
            true_boxes.append(targets.box.numpy() * 1000.0)
            valid.append(targets.box_valid.numpy() > 0.5)
            pred_vis.append(visibility.numpy() >= 0.5)
            true_vis.append(targets.visible.numpy() > 0.5)
    pred, truth, valid = (
        np.concatenate(pred_boxes),
        np.concatenate(true_boxes),
        np.concatenate(valid),
    )
    pv, tv = np.concatenate(pred_vis), np.concatenate(true_vis)
    iou = box_iou(pred[valid], truth[valid])
    centre = centre_error_px(pred[valid], truth[valid])
    # A head that answers the data's mean box (the target where truth-history flights keep
    # it, near the image centre) scores a fair IoU there and an R^2 of 0 here.
    pc, tc = box_centre_px(pred[valid]), box_centre_px(truth[valid])
    r2 = 1.0 - ((pc - tc) ** 2).sum(0) / ((tc - tc.mean(0)) ** 2).sum(0)
    result = {
        "checkpoint": args.checkpoint,
        "cache": args.cache,
        "decisions": len(rows),
        "with_box": int(valid.sum()),
        "iou_mean": round(float(iou.mean()), 3),
        "iou_at_least_0.5": round(float((iou >= 0.5).mean()), 3),
        "centre_error_px_median": round(float(np.median(centre)), 1),
        "centre_error_px_p90": round(float(np.percentile(centre, 90)), 1),
        "centre_r2_x": round(float(r2[0]), 3),
        "centre_r2_y": round(float(r2[1]), 3),
        "true_centre_std_px": [round(float(v), 1) for v in tc.std(0)],
        "visibility_accuracy": round(float((pv == tv).mean()), 3),
        "visible_fraction": round(float(tv.mean()), 3),
    }
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key:>24}: {value}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
