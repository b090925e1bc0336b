#!/usr/bin/env python3
"""Latency through the ROS tracker node: image publish -> TrackerOutput received.

Starts ``ros2 run cosfly_policy tracker`` as a real process, plays a synthetic episode at
it (5 frames + poses + truth per decision step, the step's last image published last so
it is the message that completes the window) and times, per decision, the wall time from
publishing that image to receiving the step's TrackerOutput. ``node_overhead`` subtracts
the decision's own ``latency_ms`` (the inference time the tracker measured), leaving the
ROS transport + window assembly the node adds (DESIGN.md section 7: goal <= 20 ms).

    bench/tracker_node_latency.py [--policy cosfly-vla] [--checkpoint ""] [--steps 30] [--json]

bench/policy_latency.py reports ``node_p95_ms`` from ``measure()`` here.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np


def measure(
    policy: str = "cosfly-vla",
    checkpoint: str = "",
    steps: int = 30,
    warmup: int = 3,
    seed: int = 0,
    domain: int | None = None,
) -> dict:
    """Run the node and return its figures (milliseconds)."""
    import rclpy
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image
    from std_msgs.msg import Header, String

    from cosfly_msgs.msg import EpisodeStatus, TargetTruth, TrackerOutput

    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain if domain is not None else 150 + os.getpid() % 50)
    os.environ["ROS_DOMAIN_ID"] = env["ROS_DOMAIN_ID"]
    args = ["ros2", "run", "cosfly_policy", "tracker", "--ros-args", "-p", f"policy:={policy}"]
    if checkpoint:
        args += ["-p", f"checkpoint:={checkpoint}"]
    log = tempfile.NamedTemporaryFile("w+", prefix="tracker-bench-", suffix=".log", delete=False)
    proc = subprocess.Popen(
        args, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True
    )

    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node("tracker_latency_bench", context=context)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(node)
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    latched = QoSProfile(
        depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
    )
    pub_image = node.create_publisher(Image, "/cosfly/camera/image_raw", reliable)
    pub_pose = node.create_publisher(PoseStamped, "/cosfly/uav/pose", reliable)
    pub_truth = node.create_publisher(TargetTruth, "/cosfly/target/truth", reliable)
    pub_status = node.create_publisher(EpisodeStatus, "/cosfly/episode/status", reliable)
    pub_prompt = node.create_publisher(String, "/cosfly/task/prompt", latched)
    received: dict[int, tuple[float, TrackerOutput]] = {}
    node.create_subscription(
        TrackerOutput,
        "/cosfly/tracker/output",
        lambda m: received.setdefault(m.step, (time.perf_counter(), m)),
        reliable,
    )

    def spin_until(pred, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and not pred():
            executor.spin_once(timeout_sec=0.002)
        return pred()

    def header(f: int) -> Header:
        ns = f * 500_000_000
        return Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id="map")

    rng = np.random.default_rng(seed)
    background = rng.integers(0, 255, (360, 640, 3), dtype=np.uint8)
    sent: dict[int, float] = {}
    try:
        pubs = (pub_image, pub_pose, pub_truth, pub_status)
        ready = spin_until(
            lambda: (
                all(p.get_subscription_count() > 0 for p in pubs)
                and node.count_publishers("/cosfly/tracker/output") > 0
            ),
            120.0,
        )
        if not ready:
            raise RuntimeError("the tracker node did not come up; log: " + log.name)
        status = EpisodeStatus(header=header(0), episode_id="bench", suite="bench")
        status.planned_frames = 5 * (steps + warmup + 2)
        pub_status.publish(status)
        pub_prompt.publish(
            String(data="Follow the pedestrian in the red jacket and dark trousers.")
        )
        spin_until(lambda: False, 0.5)
        for k in range(steps + warmup):
            for f in range(5 * k, 5 * k + 5):
                truth = TargetTruth(header=header(f), frame=f, visible=True, in_view=True)
                truth.bbox = [480.0 + k, 420.0, 500.0 + k, 480.0]
                truth.vis_frac, truth.distance = 1.0, 28.0
                truth.pose.orientation.w = 1.0
                pose = PoseStamped(header=header(f))
                pose.pose.position.x, pose.pose.position.z = 0.5 * f, 20.0
                pose.pose.orientation.w = 1.0
                image = Image(header=header(f), width=640, height=360, encoding="rgb8", step=1920)
                frame = background.copy()
                frame[170:190, 300 + k : 320 + k] = (200, 30, 30)  # a moving red blob
                image.data = frame.tobytes()
                pub_truth.publish(truth)
                pub_pose.publish(pose)
                if f == 5 * k + 4:
                    sent[k] = time.perf_counter()
                pub_image.publish(image)
                executor.spin_once(timeout_sec=0.0)
            if not spin_until(lambda k=k: k in received, 10.0):
                raise RuntimeError(f"no TrackerOutput for step {k}; log: {log.name}")
    finally:
        try:
            os.killpg(proc.pid, signal.SIGINT)
            proc.wait(timeout=10)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            os.killpg(proc.pid, signal.SIGKILL)
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
    log.close()
    os.unlink(log.name)  # reached only on success; a failure's message names the kept log

    kept = [k for k in sorted(received) if k >= warmup]
    total = np.array([(received[k][0] - sent[k]) * 1e3 for k in kept])
    inference = np.array([received[k][1].latency_ms for k in kept])
    holds = sum(
        1 for k in kept if received[k][1].visibility == 0.0 and not any(received[k][1].executed)
    )
    overhead = total - inference
    return {
        "policy": policy,
        "decisions": len(kept),
        "holds": holds,
        "node_p50_ms": round(float(np.percentile(total, 50)), 2),
        "node_p95_ms": round(float(np.percentile(total, 95)), 2),
        "node_overhead_p50_ms": round(float(np.percentile(overhead, 50)), 2),
        "node_overhead_p95_ms": round(float(np.percentile(overhead, 95)), 2),
        "node_overhead_goal_ms": 20.0,
    }


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--policy", default="cosfly-vla", help="tracker policy parameter")
    parser.add_argument("--checkpoint", default="", help="tracker checkpoint parameter")
    parser.add_argument("--steps", type=int, default=30, help="timed decision steps")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    figures = measure(args.policy, args.checkpoint, args.steps)
    if args.json:
        print(json.dumps(figures))
    else:
        print(
            f"{figures['policy']}: image publish -> TrackerOutput p50 {figures['node_p50_ms']} ms, "
            f"p95 {figures['node_p95_ms']} ms over {figures['decisions']} decisions "
            f"({figures['holds']} holds); node overhead beyond inference p95 "
            f"{figures['node_overhead_p95_ms']} ms (goal <= 20 ms)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
