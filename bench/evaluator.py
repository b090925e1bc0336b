#!/usr/bin/env python3
"""Evaluator figures: seconds to score one 90 s episode bag (goal: < 1 s without images).

The bag is written synthetically with rosbags' Writer: 180 frames at 2 Hz with a 640x360
rgb8 image, camera info, UAV pose, target truth and /clock per frame; per decision step
the episode status, the tracker output, the waypoint command and a box marker; the prompt
and the expert path once. ``cosfly_eval.evaluator.evaluate_bags`` then reads and scores it
with the image payloads skipped (the default) and read, for mcap and sqlite3.

    bench/evaluator.py [--json] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from cosfly_eval.evaluator import evaluate_bags
from cosfly_eval.synth_bag import MessageFactory, SynthEpisode, episode_messages, write_bag


def extra_contract_messages(mk: MessageFactory, frames: int, log_offset_s: float) -> list:
    """The contract topics the evaluator does not use, so the reader must pass them by."""
    t = mk.t
    out = []
    for f in range(frames):
        stamp = f * 0.5
        log = round((stamp + log_offset_s) * 1e9) + 500
        info = t["sensor_msgs/msg/CameraInfo"](
            header=mk.header(stamp, "uav/camera_optical"), height=360, width=640, distortion_model="plumb_bob",
            d=np.zeros(5), k=np.array([320.0, 0, 320, 0, 320, 180, 0, 0, 1]), r=np.eye(3).ravel(),
            p=np.array([320.0, 0, 320, 0, 0, 320, 180, 0, 0, 0, 1, 0]), binning_x=0, binning_y=0,
            roi=t["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
        )  # fmt: skip
        out.append((log, "/cosfly/camera/camera_info", info))
        clock = t["rosgraph_msgs/msg/Clock"](clock=mk.header(stamp).stamp)
        out.append((log + 1, "/clock", clock))
        if f % 5 == 4:
            cmd = t["cosfly_msgs/msg/WaypointDelta"](
                header=mk.header(stamp), dx=1.0, dy=0.0, dz=0.0, dyaw=0.0
            )
            out.append((log + 2, "/cosfly/cmd/waypoint", cmd))
            color = t["std_msgs/msg/ColorRGBA"](r=1.0, g=0.0, b=0.0, a=1.0)
            pt = t["geometry_msgs/msg/Point"]
            marker = t["visualization_msgs/msg/ImageMarker"](
                header=mk.header(stamp, "uav/camera_optical"), ns="pred", id=0, type=3, action=0,
                position=pt(x=0.0, y=0.0, z=0.0), scale=1.0, outline_color=color, filled=0, fill_color=color,
                lifetime=t["builtin_interfaces/msg/Duration"](sec=1, nanosec=0),
                points=[pt(x=300.0, y=150.0, z=0.0), pt(x=340.0, y=150.0, z=0.0), pt(x=340.0, y=210.0, z=0.0)],
                outline_colors=[],
            )  # fmt: skip
            out.append((log + 3, "/cosfly/viz/boxes", marker))
    out.append(
        (
            round(log_offset_s * 1e9) - 5_000_000,
            "/cosfly/task/prompt",
            t["std_msgs/msg/String"](data="Follow the pedestrian in red."),
        )
    )
    return out


def write_episode_bag(path: Path, storage: str) -> dict:
    mk = MessageFactory()
    n = 180
    t = np.arange(n) * 0.5
    vis = np.ones(n, bool)
    vis[60:72] = False
    ep = SynthEpisode(
        "seen-test-0001", vis, planned_frames=n, distance=28 + 2 * np.sin(t / 9),
        uav_xyz=np.stack([1.2 * t, np.zeros(n), np.full(n, 20.0)], 1), images=True,
    )  # fmt: skip
    msgs = episode_messages(ep, mk, log_offset_s=10.0) + extra_contract_messages(mk, n, 10.0)
    write_bag(path, msgs, storage=storage)
    size = sum(p.stat().st_size for p in path.iterdir())
    return {"messages": len(msgs), "bag_mb": size / 1e6}


def time_eval(path: Path, skip_images: bool, repeats: int) -> tuple[float, dict]:
    times = []
    result = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        ev = evaluate_bags([path], skip_images=skip_images)
        times.append(time.perf_counter() - t0)
        result = ev.results[0]
        assert result.valid and not ev.errors, (result.reason, ev.errors)
    return statistics.median(times), result.to_dict()


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--json", action="store_true", help="print one JSON object of the figures")
    ap.add_argument("--repeats", type=int, default=3, help="runs per case; the median is reported")
    args = ap.parse_args()
    figures: dict = {
        "episode_s": 90.0,
        "frames": 180,
        "repeats": args.repeats,
        "goal_s_without_images": 1.0,
    }
    with tempfile.TemporaryDirectory(prefix="cosfly-bench-eval-") as tmp:
        for storage in ("mcap", "sqlite3"):
            path = Path(tmp) / storage
            info = write_episode_bag(path, storage)
            skip_s, r1 = time_eval(path, True, args.repeats)
            full_s, r2 = time_eval(path, False, args.repeats)
            assert r1 == r2
            figures[storage] = {
                **info,
                "seconds_without_images": round(skip_s, 4),
                "seconds_with_images": round(full_s, 4),
            }
    figures["goal_met"] = all(
        figures[s]["seconds_without_images"] < 1.0 for s in ("mcap", "sqlite3")
    )
    if args.json:
        print(json.dumps(figures))
    else:
        for storage in ("mcap", "sqlite3"):
            f = figures[storage]
            print(
                f"{storage}: {f['messages']} messages, {f['bag_mb']:.0f} MB; "
                f"{f['seconds_without_images']:.3f} s without images, {f['seconds_with_images']:.3f} s with"
            )
        print(
            f"goal (< 1 s per 90 s episode without images): {'met' if figures['goal_met'] else 'MISSED'}"
        )


if __name__ == "__main__":
    main()
