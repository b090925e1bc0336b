"""Every contract message and the service cross a process boundary over Fast DDS intact."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rclpy  # noqa: E402,F401  (a missing ROS install must fail, not skip)
from contract_samples import assert_msgs_equal, sample_messages  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402

from cosfly_msgs.msg import EpisodeStatus, TargetTruth, TrackerOutput, WaypointDelta  # noqa: E402
from cosfly_msgs.srv import ResetEpisode  # noqa: E402

PEER = Path(__file__).with_name("echo_peer.py")


@pytest.fixture
def echo_peer(tmp_path):
    log = open(tmp_path / "peer.log", "wb")
    proc = subprocess.Popen([sys.executable, str(PEER)], stdout=log, stderr=subprocess.STDOUT)
    yield proc
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
    log.close()


def test_every_message_round_trips_between_processes(echo_peer, ros_node):
    samples = sample_messages()
    topics = {
        WaypointDelta: "/rt/waypoint",
        TargetTruth: "/rt/truth",
        TrackerOutput: "/rt/output",
        EpisodeStatus: "/rt/status",
    }
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    received: dict[type, list] = {t: [] for t in topics}
    publishers = {}
    for msg_type, topic in topics.items():
        publishers[msg_type] = ros_node.create_publisher(msg_type, topic, qos)
        ros_node.create_subscription(
            msg_type, topic + "/echo", lambda m, t=msg_type: received[t].append(m), qos
        )
    # Wait until the peer's subscriptions and echo publishers have matched ours.
    assert ros_node.spin_until(
        lambda: all(p.get_subscription_count() > 0 for p in publishers.values()), timeout=20
    ), "the echo peer never subscribed"
    for msg_type in topics:
        assert ros_node.spin_until(
            lambda t=msg_type: ros_node.count_publishers(topics[t] + "/echo") > 0, timeout=20
        )

    def all_echoed() -> bool:
        return all(len(received[type(m)]) >= 1 for m in samples)

    def publish_all() -> None:
        for msg in samples:
            publishers[type(msg)].publish(msg)

    # Volatile topics drop what is published before both directions have matched, so
    # publish again until every echo is back.
    deadline = 30.0
    for _ in range(int(deadline)):
        publish_all()
        if ros_node.spin_until(all_echoed, timeout=1.0):
            break
    assert all_echoed(), f"echoes: { {t.__name__: len(v) for t, v in received.items()} }"
    for msg in samples:
        assert_msgs_equal(msg, received[type(msg)][0])


def test_reset_service_round_trips_between_processes(echo_peer, ros_node):
    client = ros_node.create_client(ResetEpisode, "/rt/reset")
    assert ros_node.spin_until(lambda: client.service_is_ready(), timeout=20)
    request = ResetEpisode.Request(
        suite="unseen-test", episode_id="unseen-test-0042", seed=4294967295
    )
    # Fast DDS can report the service ready before the server has matched our reply reader,
    # and an answer sent then is lost; so ask again (the peer's answer is idempotent).
    for _ in range(6):
        future = client.call_async(request)
        if ros_node.spin_until(future.done, timeout=5):
            break
        client.remove_pending_request(future)
    assert future.done(), "the echo peer never answered the reset request in 30 s"
    response = future.result()
    assert response.ok is True
    assert response.message == "unseen-test|4294967295"
    assert response.episode_id == "unseen-test-0042"


def test_samples_fill_every_field_with_non_default_values():
    # Guards the round-trip tests above: a field left at its default would pass trivially.
    for msg in sample_messages():
        default = type(msg)()
        for field in msg.get_fields_and_field_types():
            if field == "header":
                continue
            value, empty = getattr(msg, field), getattr(default, field)
            same = (
                np.array_equal(np.asarray(value), np.asarray(empty))
                if not hasattr(value, "get_fields_and_field_types")
                else value == empty
            )
            assert not same, f"{type(msg).__name__}.{field} is left at its default"
