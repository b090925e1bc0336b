#!/usr/bin/env python3
"""MAVLink bridge benchmark: WaypointDelta-to-setpoint latency, setpoint rate and jitter.

Starts the test vehicle emulator (tests/mavlink/emulator.py, ArduPilot over TCP or PX4
over UDP on loopback), runs the real node (``ros2 run cosfly_sim mavlink_bridge``) with
arm:=true, and once it hovers publishes WaypointDelta messages over DDS. For each delta
the latency is the time from the publish call to the first SET_POSITION_TARGET_LOCAL_NED
carrying the new target that reaches the emulator. The stream rate and jitter are measured
on the emulator's receive times between deltas (the immediate send after a delta restarts
the stream's phase, so those intervals are left out of the jitter).

    bench/mavlink.py                 # human-readable
    bench/mavlink.py --json          # one JSON object: latency_ms, setpoint_hz, jitter_ms, ...
    bench/mavlink.py --autopilot px4 --deltas 40
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "mavlink"))


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(round(q / 100.0 * (len(ordered) - 1))))]


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--autopilot", choices=("ardupilot", "px4"), default="ardupilot")
    parser.add_argument(
        "--deltas", type=int, default=30, help="waypoint deltas to send (default 30)"
    )
    parser.add_argument(
        "--period", type=float, default=0.5, help="seconds between deltas (default 0.5)"
    )
    parser.add_argument(
        "--setpoint-hz", type=float, default=20.0, help="bridge setpoint_hz (default 20)"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()

    import rclpy
    from emulator import VehicleEmulator
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    from cosfly_msgs.msg import WaypointDelta

    os.environ.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))
    say = (lambda *a: print(*a, file=sys.stderr)) if args.json else print
    emulator = VehicleEmulator(autopilot=args.autopilot).start()
    cmd = [
        "ros2", "run", "cosfly_sim", "mavlink_bridge", "--ros-args",
        "-p", f"url:={emulator.url}", "-p", f"autopilot:={args.autopilot}", "-p", "arm:=true",
        "-p", "takeoff_alt:=5.0", "-p", f"setpoint_hz:={args.setpoint_hz}",
    ]  # fmt: skip
    log = open(os.devnull, "wb")
    node_proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    rclpy.init()
    node = rclpy.create_node("bench_mavlink")
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    publisher = node.create_publisher(WaypointDelta, "/cosfly/cmd/waypoint", reliable)
    try:
        say(f"waiting for the {args.autopilot} emulator to be armed and hovering...")
        deadline = time.monotonic() + 40.0
        while not (
            emulator.armed and emulator.in_control_mode() and emulator.position_enu()[2] > 4.7
        ):
            if time.monotonic() > deadline or node_proc.poll() is not None:
                raise RuntimeError("the bridge did not take off in 40 s")
            time.sleep(0.1)
        time.sleep(1.5)  # let the bridge settle into HOLD
        while publisher.get_subscription_count() == 0:
            time.sleep(0.05)

        latencies, sends = [], []
        for i in range(args.deltas):
            dx = 1.0 if i % 2 == 0 else -1.0
            seen = len(emulator.setpoints)
            before = emulator.setpoints[-1]
            msg = WaypointDelta()
            msg.header.frame_id = "map"
            msg.dx = dx
            t_pub = time.monotonic()
            publisher.publish(msg)
            # The new target is 1 m east of the last one: ENU x is NED y on the wire. Look
            # only at new records and sleep between looks: this thread shares the GIL with
            # the emulator, whose receive times we are measuring.
            got = None
            while time.monotonic() - t_pub < 1.0 and got is None:
                time.sleep(0.002)
                records = emulator.setpoints[seen:]
                seen += len(records)
                got = next((s for s in records if s.t >= t_pub and abs(s.y - before.y) > 0.5), None)
            if got is None:
                say(f"delta {i}: no new setpoint within 1 s")
            else:
                latencies.append((got.t - t_pub) * 1000.0)
                sends.append(got.t)
            time.sleep(max(0.0, args.period - (time.monotonic() - t_pub)))

        stream = [s.t for s in emulator.setpoints if s.t >= sends[0]] if sends else []
        send_set = set(sends)
        intervals = [
            (b - a) * 1000.0 for a, b in zip(stream, stream[1:], strict=False) if b not in send_set
        ]
        duration = stream[-1] - stream[0] if len(stream) > 1 else math.nan
        result = {
            "latency_ms": round(statistics.median(latencies), 3) if latencies else None,
            "latency_p95_ms": round(percentile(latencies, 95), 3) if latencies else None,
            "latency_max_ms": round(max(latencies), 3) if latencies else None,
            "setpoint_hz": round((len(stream) - 1) / duration, 3) if len(stream) > 1 else None,
            "jitter_ms": round(statistics.pstdev(intervals), 3) if len(intervals) > 1 else None,
            "interval_p99_ms": round(percentile(intervals, 99), 3) if intervals else None,
            "setpoint_hz_configured": args.setpoint_hz,
            "deltas": args.deltas,
            "deltas_lost": args.deltas - len(latencies),
            "autopilot": args.autopilot,
            "transport": emulator.url.split(":")[0],
        }
    finally:
        node.destroy_node()
        rclpy.shutdown()
        node_proc.terminate()
        try:
            node_proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            node_proc.kill()
        emulator.stop()
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key:24s} {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
