"""The expert node survives a malformed privileged chunk and answers the next good one."""

from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time
from cosfly_sim.bridge_node import LATCHED_1, RELIABLE_10, TOPIC_CMD, TOPIC_EXPERT_CHUNK

from cosfly_msgs.msg import TrackerOutput, WaypointDelta


def _chunk_msg(step: int, values: np.ndarray, horizon: int = 8) -> TrackerOutput:
    msg = TrackerOutput(step=step, horizon=horizon, policy="expert")
    msg.header.stamp = Time(sec=2 + 2 * step, nanosec=0)
    msg.header.frame_id = "map"
    msg.action_chunk = values.astype(np.float32).ravel().tolist()
    msg.bbox = [400.0, 300.0, 420.0, 360.0]
    msg.visibility = 1.0
    return msg


def test_malformed_chunk_is_logged_and_the_node_answers_the_next(launch, ros_node):
    expert = launch("cosfly_sim", "expert")
    commands: list[WaypointDelta] = []
    ros_node.create_subscription(WaypointDelta, TOPIC_CMD, commands.append, RELIABLE_10)
    pub = ros_node.create_publisher(TrackerOutput, TOPIC_EXPERT_CHUNK, LATCHED_1)
    assert ros_node.spin_until(lambda: pub.get_subscription_count() > 0, timeout=30), expert.log()

    pub.publish(_chunk_msg(0, np.ones(5)))  # horizon 8 but only 5 numbers
    assert ros_node.spin_until(lambda: "not answering" in expert.log(), timeout=15), expert.log()
    assert expert.alive() and not commands

    good = np.tile([1.5, -0.5, 0.25, 0.1], (8, 1))
    pub.publish(_chunk_msg(1, good))
    assert ros_node.spin_until(lambda: len(commands) == 1, timeout=15), expert.log()
    cmd = commands[0]
    assert (cmd.dx, cmd.dy, cmd.dz) == (1.5, -0.5, 0.25)
    assert abs(cmd.dyaw - 0.1) < 1e-6 and cmd.header.stamp.sec == 4
    assert expert.alive()
