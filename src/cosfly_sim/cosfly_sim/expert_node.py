"""``ros2 run cosfly_sim expert``: the privileged expert as a policy on the ROS graph.

Closes the loop before learned policies exist. The sim bridge publishes the expert's chunk
for each awaited decision on ``/cosfly/sim/expert_chunk`` (stamped with the decision time);
this node runs ``ExpertPolicy`` on it and answers with

- ``/cosfly/cmd/waypoint`` (WaypointDelta, stamped with the decision time): the chunk's
  first delta;
- ``/cosfly/tracker/output`` (TrackerOutput, policy "expert") so the recorder and the
  evaluator see the decision like any other policy's.

``/cosfly/episode/status`` tells it which episode runs (logged; the policy is reset at every
new episode). It needs no camera frames, so it costs almost nothing.
"""

from __future__ import annotations

import signal
import sys
import time

import numpy as np
import rclpy
from cosfly_policy.interface import Window
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from std_msgs.msg import String

from cosfly_msgs.msg import EpisodeStatus, TrackerOutput, WaypointDelta
from cosfly_sim import ros_convert as rc
from cosfly_sim.bridge_node import (
    LATCHED_1,
    RELIABLE_10,
    TOPIC_CMD,
    TOPIC_EXPERT_CHUNK,
    TOPIC_PROMPT,
    TOPIC_STATUS,
)
from cosfly_sim.expert_policy import ExpertPolicy
from cosfly_sim.limits import IMAGE_HEIGHT, IMAGE_WIDTH
from cosfly_sim.topics import TOPIC_OUTPUT

_STATE_NAMES = {
    EpisodeStatus.RUNNING: "RUNNING",
    EpisodeStatus.DONE: "DONE",
    EpisodeStatus.COLLISION: "COLLISION",
    EpisodeStatus.ABORTED: "ABORTED",
}


class ExpertNode(Node):
    def __init__(self):
        super().__init__("cosfly_expert")
        self.policy = ExpertPolicy()
        self.prompt = ""
        self.episode_id = ""
        self.pub_cmd = self.create_publisher(WaypointDelta, TOPIC_CMD, RELIABLE_10)
        self.pub_out = self.create_publisher(TrackerOutput, TOPIC_OUTPUT, RELIABLE_10)
        self.create_subscription(TrackerOutput, TOPIC_EXPERT_CHUNK, self._on_chunk, LATCHED_1)
        self.create_subscription(EpisodeStatus, TOPIC_STATUS, self._on_status, RELIABLE_10)
        self.create_subscription(String, TOPIC_PROMPT, self._on_prompt, LATCHED_1)
        self.get_logger().info(f"expert policy answering from {TOPIC_EXPERT_CHUNK}")

    def _on_prompt(self, msg: String) -> None:
        self.prompt = msg.data

    def _on_status(self, msg: EpisodeStatus) -> None:
        if msg.episode_id != self.episode_id:
            self.episode_id = msg.episode_id
            self.policy.reset()
            self.get_logger().info(
                f"episode {msg.episode_id} ({msg.suite}, {msg.map_family}, "
                f"{msg.difficulty or 'ungraded'}, {msg.planned_frames} frames)"
            )
        if msg.state != 0:
            self.get_logger().info(
                f"episode {msg.episode_id} ended: {_STATE_NAMES.get(msg.state, msg.state)} "
                f"after {msg.frame} frames, {msg.step} steps"
            )

    def _on_chunk(self, msg: TrackerOutput) -> None:
        started = time.perf_counter()
        # No de-duplication by content: a rerun of the same episode repeats its chunks
        # exactly, and the bridge itself ignores (and counts) a second answer to a step.
        seconds = rc.stamp_ns(msg.header.stamp) * 1e-9
        try:  # a malformed chunk message (e.g. horizon vs length) must not stop the node
            window = Window(
                frames=np.zeros((0, IMAGE_HEIGHT, IMAGE_WIDTH, 3), np.uint8),  # blind expert
                prompt=self.prompt,
                poses=np.zeros((0, 4)),
                boxes=np.zeros((0, 4), np.float32),
                visible=np.zeros(0, bool),
                step=int(msg.step),
                stamp=seconds,
                privileged=rc.privileged_from_expert_chunk(msg),
            )
            prediction = self.policy.predict(window)
        except Exception as exc:  # noqa: BLE001 - logged, the bridge holds this step
            self.get_logger().error(f"step {msg.step}: {type(exc).__name__}: {exc}; not answering")
            return
        if not prediction.is_finite():
            self.get_logger().error(f"step {msg.step}: non-finite expert chunk; not answering")
            return
        delta = np.asarray(prediction.chunk[0], dtype=np.float64)
        self.pub_cmd.publish(rc.waypoint_msg(delta, seconds))
        latency_ms = (time.perf_counter() - started) * 1e3
        self.pub_out.publish(
            rc.tracker_output_msg(
                seconds,
                msg.step,
                prediction.box,
                prediction.visibility,
                prediction.chunk,
                delta,
                self.policy.name,
                latency_ms,
            )
        )


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def main(args: list[str] | None = None) -> int:
    argv = sys.argv[1:] if args is None else args
    if "-h" in argv or "--help" in argv:
        print(__doc__.strip() + "\n\nusage: ros2 run cosfly_sim expert (no parameters)")
        return 0
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _interrupt)
    node = None
    try:
        node = ExpertNode()
        while rclpy.ok():
            rclpy.spin_once(node, timeout_sec=0.1)  # wakes up so signals are handled
    except KeyboardInterrupt:
        pass
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
