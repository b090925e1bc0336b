#!/usr/bin/env python3
"""Does TinyVL need the box crop for ~20 px targets? A small measurement on real sim frames.

Rolls out a few expert episodes in the PyBullet sim, builds 5-frame windows (previous boxes
and visibility from the truth, the paper's protocol) and trains the tiny CosFly-VLA config
on the box (and visibility) loss for a few hundred steps, twice: with the crop of the
current frame around the last known box, and with the crop blanked (so only the 160x90
downscaled frames and the state history remain). Reports the held-out episode's box IoU
and centre error (px on 640x360), next to a constant-velocity extrapolation of the
previous boxes (no image at all). The current frame is shifted by a random offset of up to
``--jitter-px`` (see ``jitter``), so the answer must come from the pixels.

    python bench/small_target_crop.py --json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from cosfly_policy.interface import Window
from cosfly_policy.models.cosfly_vla import CosFlyVLA, CosFlyVLAConfig
from cosfly_policy.models.cosfly_vla.processing import (
    collate,
    collate_targets,
    make_targets,
    process_window,
)
from cosfly_sim.limits import HISTORY_FRAMES
from tqdm import tqdm


def rollout(env, suite: str, family: str, map_seed: int, seed: int, frames: int):
    from cosfly_sim.generation import sample_spec

    spec = sample_spec(env, suite, family, map_seed, seed, planned_frames=frames)
    records = list(env.reset(spec))
    chunks = []
    while not env.done:
        chunk = env.expert_chunk()
        chunks.append(chunk)
        records += env.step(chunk[0]).frames
    return spec.prompt, records, chunks


def windows_of(prompt: str, records, chunks) -> list[tuple[Window, np.ndarray, bool, np.ndarray]]:
    k = HISTORY_FRAMES
    out = []
    for step, chunk in enumerate(chunks):
        recs = records[step * k : step * k + k]
        if len(recs) < k:
            break
        window = Window(
            frames=np.stack([r.image for r in recs]),
            prompt=prompt,
            poses=np.stack([r.uav_pose for r in recs]).astype(np.float64),
            boxes=np.stack([r.truth.bbox for r in recs[:-1]]).astype(np.float64),
            visible=np.array([r.truth.visible for r in recs[:-1]]),
            step=step,
        )
        out.append((window, recs[-1].truth.bbox, bool(recs[-1].truth.visible), chunk))
    return out


def save_windows(path: Path, train, test, sizes) -> None:
    """Cache the rollout windows as plain arrays (npz, no pickle)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    items = train + test
    np.savez_compressed(
        path,
        frames=np.stack([w.frames for w, *_ in items]),
        poses=np.stack([w.poses for w, *_ in items]),
        boxes=np.stack([w.boxes for w, *_ in items]),
        visible=np.stack([w.visible for w, *_ in items]),
        prompts=np.array([w.prompt for w, *_ in items]),
        box=np.stack([b for _, b, _, _ in items]),
        vis=np.array([v for _, _, v, _ in items]),
        chunk=np.stack([c for *_, c in items]),
        n_train=len(train),
        sizes=np.asarray(sizes),
    )


def load_windows(path: Path):
    with np.load(path, allow_pickle=False) as npz:
        d = {key: npz[key] for key in npz.files}  # decompress each array once
    items = [
        (Window(d["frames"][i], str(d["prompts"][i]), d["poses"][i], d["boxes"][i],
                d["visible"][i], step=i), d["box"][i], bool(d["vis"][i]), d["chunk"][i])
        for i in range(len(d["box"]))
    ]  # fmt: skip
    n = int(d["n_train"])
    return items[:n], items[n:], list(d["sizes"])


def jitter(items, max_px: int, seed: int):
    """Shift each window's current frame (and its true box) by a random image offset, as an
    unmodelled yaw/position jitter would: the expert keeps the target nearly still in the
    image, so without this the previous boxes alone give the answer and the test measures
    nothing visual. Offsets stay within +-max_px horizontally and half that vertically."""
    rng = np.random.default_rng(seed)
    out = []
    for window, box, vis, chunk in items:
        dx = int(rng.integers(-max_px, max_px + 1))
        dy = int(rng.integers(-max_px // 2, max_px // 2 + 1))
        frames = window.frames.copy()
        current = np.full_like(frames[-1], 110)
        h, w = current.shape[:2]
        src = frames[-1][max(0, -dy) : h - max(0, dy), max(0, -dx) : w - max(0, dx)]
        current[max(0, dy) : max(0, dy) + src.shape[0], max(0, dx) : max(0, dx) + src.shape[1]] = (
            src
        )
        frames[-1] = current
        shift = np.array([dx / w, dy / h, dx / w, dy / h]) * 1000.0
        new_box = np.clip(box + shift, 0, 1000) if box[2] > box[0] else box
        moved = Window(
            frames, window.prompt, window.poses, window.boxes, window.visible, window.step
        )
        out.append((moved, new_box.astype(np.float32), vis, chunk))
    return out


def extrapolate(window: Window) -> np.ndarray:
    b = window.boxes
    return np.clip(b[-1] + (b[-1] - b[-2]), 0, 1000)


def box_metrics(pred: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    valid = (truth[:, 2] > truth[:, 0]) & (truth[:, 3] > truth[:, 1])
    p, t = torch.tensor(pred[valid] / 1000.0), torch.tensor(truth[valid] / 1000.0)
    inter = (torch.minimum(p[:, 2:], t[:, 2:]) - torch.maximum(p[:, :2], t[:, :2])).clamp(min=0)
    area = lambda b: (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])  # noqa: E731
    iou = inter.prod(-1) / (area(p) + area(t) - inter.prod(-1)).clamp(min=1e-9)
    scale = np.array([640.0, 360.0]) / 1000.0
    centre = lambda b: (b[:, :2] + b[:, 2:]) / 2 * scale  # noqa: E731
    err = np.linalg.norm(centre(pred[valid]) - centre(truth[valid]), axis=1)
    return {"iou": float(iou.mean()), "centre_px": float(err.mean()), "n": int(valid.sum())}


def train_and_eval(train, test, use_crop: bool, steps: int, seed: int) -> dict[str, float]:
    torch.manual_seed(seed)
    config = CosFlyVLAConfig.tiny()
    config.loss.act = 0.0  # this measures grounding only
    config.loss.box_l1 = 5.0
    config.loss.giou = 2.0
    model = CosFlyVLA(config)

    def batch(items):
        inputs = collate([process_window(w, config.processing) for w, *_ in items])
        if not use_crop:
            inputs.crop.zero_()
            inputs.crop_box.zero_()
        targets = collate_targets([make_targets(c, b, v) for _, b, v, c in items])
        return inputs, targets

    train_batches = [batch(train[i : i + 8]) for i in range(0, len(train), 8)]
    test_inputs, _ = batch(test)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.0)
    gen = torch.Generator().manual_seed(seed)
    label = "crop" if use_crop else "no crop"
    for i in tqdm(range(steps), desc=f"train ({label})", file=sys.stderr):
        inputs, targets = train_batches[i % len(train_batches)]
        loss = model(inputs, targets, generator=gen)
        opt.zero_grad()
        loss.total.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
    model.eval()
    with torch.no_grad():
        binputs = model.backbone_inputs(test_inputs)
        z, _ = model.encode(binputs)
        pred = model.answer_heads(z, binputs)[0].numpy() * 1000.0
    return box_metrics(pred, np.stack([b for _, b, _, _ in test]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--train-episodes", type=int, default=3)
    ap.add_argument("--frames", type=int, default=150, help="frames per episode")
    ap.add_argument("--steps", type=int, default=200, help="training steps per variant")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jitter-px", type=int, default=32, help="current-frame shift (0: none)")
    ap.add_argument("--cache", default="", help="npz of the rollout windows to reuse / write")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    t0 = time.time()
    cache = Path(args.cache) if args.cache else None
    if cache is not None and cache.is_file():
        train, test, sizes = load_windows(cache)
    else:
        from cosfly_sim.env import TrackingEnv

        env = TrackingEnv(render=True)
        train, sizes = [], []
        for i in tqdm(range(args.train_episodes), desc="expert rollouts", file=sys.stderr):
            prompt, records, chunks = rollout(env, "train", "downtown", 1 + i, i, args.frames)
            train += windows_of(prompt, records, chunks)
            sizes += [
                (r.truth.bbox[3] - r.truth.bbox[1]) * 0.36 for r in records if r.truth.in_view
            ]
        prompt, records, chunks = rollout(env, "train", "downtown", 50, 99, args.frames)
        test = windows_of(prompt, records, chunks)
        if cache is not None:
            save_windows(cache, train, test, sizes)
    rollout_s = time.time() - t0
    if args.jitter_px > 0:
        train = jitter(train, args.jitter_px, args.seed + 1)
        test = jitter(test, args.jitter_px, args.seed + 2)

    extrap = box_metrics(
        np.stack([extrapolate(w) for w, *_ in test]), np.stack([b for _, b, _, _ in test])
    )
    print(f"extrapolation: {extrap}", file=sys.stderr)
    with_crop = train_and_eval(train, test, True, args.steps, args.seed)
    print(f"with crop: {with_crop}", file=sys.stderr)
    without = train_and_eval(train, test, False, args.steps, args.seed)
    print(f"without crop: {without}", file=sys.stderr)
    result = {
        "target_height_px_p5_p50_p95": [
            round(float(v), 1) for v in np.percentile(sizes, [5, 50, 95])
        ],
        "train_windows": len(train),
        "test_windows": len(test),
        "steps": args.steps,
        "jitter_px": args.jitter_px,
        "with_crop": with_crop,
        "without_crop": without,
        "constant_velocity_extrapolation": extrap,
        "rollout_s": round(rollout_s, 1),
        "total_s": round(time.time() - t0, 1),
    }
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key:>32}: {value}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
