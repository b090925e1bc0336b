"""The live evaluator node (a real process over DDS) scores episodes as they end, with the
same metrics as the bag evaluator."""

from __future__ import annotations

import json

import numpy as np
import pytest
from cosfly_eval.synth_bag import COLLISION, SynthEpisode, episode_messages


def to_rclpy(topic, msg):
    """A rosbags message -> the rclpy message of the same type (via CDR bytes)."""
    import importlib

    from cosfly_eval.bag_io import contract_typestore
    from rclpy.serialization import deserialize_message

    pkg, _, name = msg.__msgtype__.split("/")
    cls = getattr(importlib.import_module(f"{pkg}.msg"), name)
    return cls, deserialize_message(
        bytes(contract_typestore().serialize_cdr(msg, msg.__msgtype__)), cls
    )


@pytest.mark.timeout(120)
def test_node_scores_each_episode_as_it_ends(launch, ros_node):
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import String

    node_proc = launch("cosfly_eval", "evaluator", params={"grace_s": 0.5})
    rows = []
    ros_node.create_subscription(
        String, "/cosfly/eval/episode", lambda m: rows.append(json.loads(m.data)), 10
    )

    vis = np.ones(20, bool)
    vis[3:7] = False  # SR True (16/20), TCR 13/20, ATF 3
    uav = np.tile([3.0, 4.0, 0.0], (20, 1))
    expert = np.zeros((20, 3))
    expert[0] = uav[0]  # both start at the start pose; 5 m apart after: ADE 19 * 5 / 20
    a = SynthEpisode(
        "seen-test-0001",
        vis,
        planned_frames=20,
        vis_frac=np.ones(20),
        uav_xyz=uav,
        expert_xyz=expert,
    )
    b = SynthEpisode(
        "seen-test-0002", np.ones(12, bool), planned_frames=20, steps=2, state=COLLISION
    )  # ATF 1
    msgs = episode_messages(a) + episode_messages(b, log_offset_s=30.0)
    pubs = {}
    for _, topic, msg in msgs:
        if topic not in pubs:
            cls, _ = to_rclpy(topic, msg)
            qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
            if topic == "/cosfly/expert/path":
                qos.durability = DurabilityPolicy.TRANSIENT_LOCAL
            pubs[topic] = ros_node.create_publisher(cls, topic, qos)
    assert ros_node.spin_until(
        lambda: all(p.get_subscription_count() > 0 for p in pubs.values()), 30
    ), node_proc.log()
    # A reliable writer can drop its first sample right after matching (seen once on a fresh
    # clone: frame 0's truth missing); let the handshake settle before publishing.
    ros_node.spin_until(lambda: False, 0.5)
    for _, topic, msg in sorted(msgs, key=lambda m: m[0]):
        pubs[topic].publish(to_rclpy(topic, msg)[1])
        ros_node.spin_until(lambda: False, 0.002)
    assert ros_node.spin_until(lambda: len(rows) >= 2, 30), node_proc.log()
    first, second = rows
    assert first["valid"] and second["valid"], (
        [(r["episode_id"], r["reason"]) for r in rows],
        node_proc.log()[-3000:],
    )
    assert first["episode_id"] == "seen-test-0001" and first["valid"] is True
    assert (first["sr"], first["atf"], first["frames"]) == (True, 3, 20)
    assert first["tcr"] == pytest.approx(13 / 20) and first["ade"] == pytest.approx(4.75)
    assert second["episode_id"] == "seen-test-0002"
    assert (second["sr"], second["atf"], second["collision"]) == (False, 1, True)
    assert "seen-test-0001 [seen-test Easy] sr=yes" in node_proc.log()
