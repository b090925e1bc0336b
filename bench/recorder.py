#!/usr/bin/env python3
"""Recorder figures: sustained write rate, drops at camera rate over DDS, recovery time.

1. write: the recorder core writing one decision step's worth of traffic over and over
   (5 frames of 640x360 rgb8 image + camera_info + pose + truth, then status, tracker
   output, waypoint, viz box), in MB/s and messages/s, for mcap, sqlite3 and JPEG mode.
2. dds: the recorder node as a real process (``ros2 run cosfly_eval recorder``) and a
   publisher node shaped like the sim bridge, at the 2 Hz camera rate (goal: zero drops)
   and at a stress rate, with reliable (lockstep) and best-effort (free-running) sensors.
3. recovery: a process writing a 90 s episode at 2 Hz (180 frames) is killed with SIGKILL;
   seconds for ``recover`` to rebuild the open segment, and the messages it restored.

    bench/recorder.py [--json] [--seconds 15] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np
from cosfly_eval.recorder import Recorder, RecorderConfig
from cosfly_eval.recovery import recover

from cosfly_eval import bag_io

TS = bag_io.contract_typestore()
T = TS.types
W, H = 640, 360


def _ser(msg) -> bytes:
    return bytes(TS.serialize_cdr(msg, msg.__msgtype__))


def _header(sec: int):
    return T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=sec, nanosec=0), frame_id="map"
    )


def step_traffic(seed: int = 0) -> list[tuple[str, bytes]]:
    """(topic, CDR) of one decision step: 5 camera frames and one decision."""
    rng = np.random.default_rng(seed)
    pixels = rng.integers(0, 255, (H, W, 3), dtype=np.uint8)
    image = _ser(
        T["sensor_msgs/msg/Image"](
            header=_header(1),
            height=H,
            width=W,
            encoding="rgb8",
            is_bigendian=0,
            step=W * 3,
            data=pixels.reshape(-1),
        )
    )
    from geometry_msgs.msg import PoseStamped
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import CameraInfo
    from visualization_msgs.msg import ImageMarker

    from cosfly_msgs.msg import EpisodeStatus, TargetTruth, TrackerOutput, WaypointDelta

    out = TrackerOutput(horizon=8, policy="cosfly-vla")
    out.action_chunk = [0.1] * 32
    frames = []
    for _ in range(5):
        frames += [
            ("/cosfly/camera/image_raw", image),
            ("/cosfly/camera/camera_info", serialize_message(CameraInfo(width=W, height=H))),
            ("/cosfly/uav/pose", serialize_message(PoseStamped())),
            ("/cosfly/target/truth", serialize_message(TargetTruth())),
        ]
    frames += [
        ("/cosfly/episode/status", serialize_message(EpisodeStatus(episode_id="bench"))),
        ("/cosfly/tracker/output", serialize_message(out)),
        ("/cosfly/cmd/waypoint", serialize_message(WaypointDelta())),
        ("/cosfly/viz/boxes", serialize_message(ImageMarker())),
    ]
    return frames


def bench_write(seconds: float, storage: str, image_format: str = "raw") -> dict:
    traffic = step_traffic()
    with tempfile.TemporaryDirectory() as tmp:
        rec = Recorder(
            RecorderConfig(
                output=tmp, storage=storage, image_format=image_format, segment_seconds=30.0
            )
        )
        n = nbytes = 0
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            for topic, data in traffic:
                rec.handle(topic, data)
                n += 1
                nbytes += len(data)
        rec.close()
        elapsed = time.perf_counter() - t0
        on_disk = sum(p.stat().st_size for p in Path(tmp).rglob("*") if p.is_file())
    return {
        "storage": storage,
        "image_format": image_format,
        "input_mb_s": round(nbytes / elapsed / 1e6, 1),
        "messages_s": round(n / elapsed),
        "camera_frames_s": round(n / len(traffic) * 5 / elapsed, 1),
        "disk_mb_s": round(on_disk / elapsed / 1e6, 1),
    }


def bench_dds(seconds: float, rate_hz: float, sensor_qos: str, tmp: Path) -> dict:
    """Publish bridge-shaped traffic at ``rate_hz`` camera frames for ``seconds``; count."""
    import rclpy
    from cosfly_eval.recorder_node import message_class
    from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
    from rclpy.serialization import deserialize_message

    out = tmp / f"dds-{sensor_qos}-{rate_hz:g}"
    proc = subprocess.Popen(
        ["ros2", "run", "cosfly_eval", "recorder", "--ros-args", "-p", f"output:={out}"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("bench_recorder_pub", context=context)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(node)
    sensor = (
        qos_profile_sensor_data
        if sensor_qos == "best_effort"
        else QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    )
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    traffic = step_traffic()
    types = {
        t: message_class(m)
        for t, m in [
            ("/cosfly/camera/image_raw", "sensor_msgs/msg/Image"),
            ("/cosfly/camera/camera_info", "sensor_msgs/msg/CameraInfo"),
            ("/cosfly/uav/pose", "geometry_msgs/msg/PoseStamped"),
            ("/cosfly/target/truth", "cosfly_msgs/msg/TargetTruth"),
            ("/cosfly/episode/status", "cosfly_msgs/msg/EpisodeStatus"),
            ("/cosfly/tracker/output", "cosfly_msgs/msg/TrackerOutput"),
            ("/cosfly/cmd/waypoint", "cosfly_msgs/msg/WaypointDelta"),
            ("/cosfly/viz/boxes", "visualization_msgs/msg/ImageMarker"),
        ]
    }
    sensors = {
        "/cosfly/camera/image_raw",
        "/cosfly/camera/camera_info",
        "/cosfly/uav/pose",
        "/cosfly/target/truth",
    }
    pubs = {
        t: node.create_publisher(cls, t, sensor if t in sensors else reliable)
        for t, cls in types.items()
    }
    msgs = [(t, deserialize_message(d, types[t])) for t, d in traffic]
    sent: Counter = Counter()
    try:
        deadline = time.monotonic() + 30
        while not all(p.get_subscription_count() for p in pubs.values()):
            executor.spin_once(timeout_sec=0.05)
            if time.monotonic() > deadline:
                raise RuntimeError("the recorder did not subscribe within 30 s")
        # five camera frames of four messages each; the decision's messages go with the 5th
        groups = [msgs[4 * k : 4 * k + 4] for k in range(5)]
        groups[4] = groups[4] + msgs[20:]
        period = 1.0 / rate_hz
        t_next = time.monotonic()
        t_end = t_next + seconds
        frame = 0
        while time.monotonic() < t_end:
            for topic, msg in groups[frame % 5]:
                pubs[topic].publish(msg)
                sent[topic] += 1
            frame += 1
            t_next += period
            while (wait := t_next - time.monotonic()) > 0:
                executor.spin_once(timeout_sec=min(wait, 0.05))
        t_drain = time.monotonic() + 2.0
        while time.monotonic() < t_drain:
            executor.spin_once(timeout_sec=0.05)
    finally:
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(timeout=30)
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
    got = Counter(m.topic for m in bag_io.iter_messages(out))
    drops = {t: sent[t] - got[t] for t in sent if sent[t] != got[t]}
    return {
        "sensor_qos": sensor_qos,
        "camera_hz": rate_hz,
        "seconds": seconds,
        "frames_sent": sent["/cosfly/camera/image_raw"],
        "messages_sent": sum(sent.values()),
        "messages_recorded": sum(got[t] for t in sent),
        "drops": sum(drops.values()),
        "drops_by_topic": drops,
    }


_KILL_CHILD = r"""
import sys, time
sys.path.insert(0, sys.argv[3])
from recorder import step_traffic
from cosfly_eval.recorder import Recorder, RecorderConfig
rec = Recorder(RecorderConfig(output=sys.argv[1], storage=sys.argv[2], segment_seconds=3600, flush_seconds=0.5))
traffic = step_traffic()
for step in range(36):  # 36 decision steps = 180 frames = a 90 s episode
    for topic, data in traffic:
        rec.handle(topic, data)
time.sleep(0.6)
rec.tick()  # what the node's 0.2 s timer does: the flush is due
print("ready", flush=True)
time.sleep(600)
"""


def bench_recovery(storage: str, tmp: Path) -> dict:
    out = tmp / f"kill-{storage}"
    child = subprocess.Popen(
        [sys.executable, "-c", _KILL_CHILD, str(out), storage, str(Path(__file__).parent)],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert child.stdout.readline().strip() == "ready"
    child.send_signal(signal.SIGKILL)
    child.wait()
    (seg,) = bag_io.find_unclosed(out)
    size = sum(p.stat().st_size for p in seg.iterdir())
    closed = sum(bag_io.bag_info(b)["message_count"] for b in bag_io.find_bags(out))
    report = recover(seg)
    return {
        "storage": storage,
        "segment_mb": round(size / 1e6, 1),
        "messages_written": 36 * len(step_traffic()),
        "messages_in_closed_segments": closed,  # before the first EpisodeStatus: run/seg-0000
        "messages_recovered": report.messages,
        "recover_s": round(report.seconds, 2),
    }


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--seconds", type=float, default=15.0, help="seconds per DDS run at 2 Hz")
    parser.add_argument(
        "--quick", action="store_true", help="short runs (smoke test of the script)"
    )
    args = parser.parse_args()
    os.environ.setdefault("ROS_DOMAIN_ID", str(201 + os.getpid() % 30))
    write_s = 1.0 if args.quick else 3.0
    dds_s = 3.0 if args.quick else args.seconds
    tmp = Path(tempfile.mkdtemp(prefix="cosfly-bench-recorder-"))
    try:
        figures = {
            "write": [
                bench_write(write_s, "mcap"),
                bench_write(write_s, "sqlite3"),
                bench_write(write_s, "mcap", "jpeg"),
            ],
            "dds": [
                bench_dds(dds_s, 2.0, "reliable", tmp),
                bench_dds(dds_s, 2.0, "best_effort", tmp),
                bench_dds(dds_s / 3, 20.0, "reliable", tmp),
                bench_dds(dds_s / 3, 20.0, "best_effort", tmp),
            ],
            "recovery": [bench_recovery("mcap", tmp), bench_recovery("sqlite3", tmp)],
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    figures["zero_drops_at_2hz"] = all(
        d["drops"] == 0 for d in figures["dds"] if d["camera_hz"] == 2.0
    )
    if args.json:
        print(json.dumps(figures))
    else:
        for w in figures["write"]:
            print(
                f"write {w['storage']:7s} {w['image_format']:4s}: {w['input_mb_s']:7.1f} MB/s in, {w['messages_s']:6d} msg/s, {w['camera_frames_s']:6.1f} frames/s"
            )
        for d in figures["dds"]:
            print(
                f"dds {d['sensor_qos']:11s} {d['camera_hz']:4.0f} Hz {d['seconds']:4.0f} s: {d['messages_recorded']}/{d['messages_sent']} recorded, drops {d['drops']} {d['drops_by_topic'] or ''}"
            )
        for r in figures["recovery"]:
            print(
                f"recover {r['storage']:7s}: {r['messages_recovered']}/{r['messages_written']} messages of a {r['segment_mb']} MB killed segment in {r['recover_s']} s"
            )
        print(f"zero drops at 2 Hz: {figures['zero_drops_at_2hz']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
