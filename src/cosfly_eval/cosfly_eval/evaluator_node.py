"""``ros2 run cosfly_eval evaluator``: scores each episode live as it ends.

A thin shell over ``evaluator.LiveEvaluator`` (the same pairing and metrics as
``cosfly-eval``): subscribes to the episode status, target truth, UAV pose, expert path and
tracker output, logs one metrics line per finished episode and publishes it as JSON
(std_msgs/String, one report.json episode row) on ``/cosfly/eval/episode``.

Parameters:
- ``grace_s`` (1.0): wall seconds to wait after an episode's terminal status for late
  frames before scoring it anyway (it is scored at once when every frame is in).
- ``publish`` (true): publish the JSON rows.
- ``report`` (""): if set, rewrite this report.json after every scored episode.
- ``run`` (""): run/seed label written into the rows.
"""

from __future__ import annotations

import json
import sys
import time

import rclpy
from cosfly_sim.ros_spin import spin_until_shutdown
from cosfly_sim.topics import (
    TOPIC_EVAL,
    TOPIC_OUTPUT,
    TOPIC_PATH,
    TOPIC_POSE,
    TOPIC_STATUS,
    TOPIC_TRUTH,
)
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

from cosfly_eval.evaluator import LiveEvaluator, metrics_line
from cosfly_msgs.msg import EpisodeStatus, TargetTruth, TrackerOutput


def _qos(depth: int, reliable: bool, latched: bool = False) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE,
    )


class EvaluatorNode(Node):
    def __init__(self):
        super().__init__("cosfly_evaluator")
        self.grace_s = float(self.declare_parameter("grace_s", 1.0).value)
        self.publish_rows = bool(self.declare_parameter("publish", True).value)
        self.report_path = str(self.declare_parameter("report", "").value)
        run = str(self.declare_parameter("run", "").value)
        self.core = LiveEvaluator(grace_s=self.grace_s, run=run)
        self.results = []
        self.pub = self.create_publisher(String, TOPIC_EVAL, _qos(10, True))
        # Sensor topics: best effort matches both the free-running (best-effort) and the
        # lockstep (reliable) publishers; a deep queue keeps bursts of frames.
        subs = [
            (EpisodeStatus, TOPIC_STATUS, _qos(100, True)),
            (TargetTruth, TOPIC_TRUTH, _qos(400, False)),
            (PoseStamped, TOPIC_POSE, _qos(400, False)),
            (Path, TOPIC_PATH, _qos(5, True, latched=True)),
            (TrackerOutput, TOPIC_OUTPUT, _qos(100, True)),
        ]
        for msg_type, topic, qos in subs:
            self.create_subscription(msg_type, topic, self._callback(topic), qos)
        self.create_timer(0.2, self._poll)
        self.get_logger().info(
            f"evaluating episodes live (grace {self.grace_s:g} s); results on {TOPIC_EVAL}"
        )

    def _callback(self, topic: str):
        def on_msg(msg) -> None:
            try:
                # Wall receive time: monotonic across episodes even though sim time restarts.
                self.core.add(topic, msg, time.time_ns())
            except Exception as err:  # a malformed message must not take the node down
                self.get_logger().warning(f"dropped a malformed {topic} message: {err}")

        return on_msg

    def _poll(self) -> None:
        try:
            scored = self.core.poll(time.time_ns())
        except Exception as err:
            self.get_logger().error(f"evaluation failed: {err}")
            return
        for result, episode in scored:
            self.results.append(result)
            try:
                self._announce(result)
                if not result.valid:
                    self.get_logger().warning(
                        f"{episode.episode_id}: received {len(episode.statuses)} statuses, "
                        f"{len(episode.truths)} truths, {len(episode.poses)} poses, "
                        f"{len(episode.paths)} expert paths, {len(episode.outputs)} outputs"
                    )
            except Exception as err:  # never lose the node over one episode's output
                self.get_logger().error(f"cannot publish the result of {result.episode_id}: {err}")

    def _announce(self, result) -> None:
        from cosfly_eval.report import episode_row, json_safe

        line = metrics_line(result)
        if result.valid:
            self.get_logger().info(line)
        else:
            self.get_logger().warning(line)
        if self.publish_rows:
            row = json_safe(episode_row(result))
            self.pub.publish(String(data=json.dumps(row, allow_nan=False)))
        if self.report_path:
            self._write_report()

    def _write_report(self) -> None:
        from cosfly_eval.report import build_report, write_json

        try:
            write_json(build_report(self.results), self.report_path)
        except OSError as err:
            self.get_logger().error(f"cannot write {self.report_path}: {err}")


def main(args=None) -> None:
    rclpy.init(args=args)
    node = None
    try:
        node = EvaluatorNode()
        spin_until_shutdown(node)
    except (ValueError, OSError) as exc:  # a bad parameter or an unwritable report path
        print(f"evaluator: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from exc
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


if __name__ == "__main__":
    main()
