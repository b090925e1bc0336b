"""Closed loop through DDS: the sim bridge (lockstep) and the tracker node as separate
processes fly one short episode; the tracker answers every executed decision step exactly
once, stamped with the decision time, and the bridge accepts every command."""

from __future__ import annotations

import math

import numpy as np
import pytest
import rclpy  # noqa: E402,F401  (a missing ROS install must fail, not skip)
from geometry_msgs.msg import PoseStamped  # noqa: E402
from nav_msgs.msg import Path as PathMsg  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402

from cosfly_msgs.msg import EpisodeStatus, TrackerOutput, WaypointDelta  # noqa: E402

SHORT_FRAMES = 30  # the pre-roll step plus 5 executed decision steps
STEPS = SHORT_FRAMES // 5 - 1
RELIABLE = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)


@pytest.fixture(scope="module")
def short_suite(tmp_path_factory):
    """One sampled downtown episode of SHORT_FRAMES frames, written as a suite file."""
    from cosfly_sim.env import TrackingEnv
    from cosfly_sim.generation import sample_spec
    from cosfly_sim.suites import SUITE_VERSION, Suite

    env = TrackingEnv(render=False)
    spec = sample_spec(env, "seen-test", "downtown", 0, 1, planned_frames=SHORT_FRAMES)
    path = tmp_path_factory.mktemp("suite") / "short.json"
    Suite("tracker-short", SUITE_VERSION, [spec]).save(path)
    return path, spec


def _stamp_ns(msg) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def _fly(launch, ros_node, suite, tracker_params: dict):
    path, spec = suite
    got = {"out": [], "cmd": [], "status": [], "pose": [], "path": []}
    ros_node.create_subscription(
        TrackerOutput, "/cosfly/tracker/output", got["out"].append, RELIABLE
    )
    ros_node.create_subscription(WaypointDelta, "/cosfly/cmd/waypoint", got["cmd"].append, RELIABLE)
    ros_node.create_subscription(
        EpisodeStatus, "/cosfly/episode/status", got["status"].append, RELIABLE
    )
    ros_node.create_subscription(PoseStamped, "/cosfly/uav/pose", got["pose"].append, RELIABLE)
    ros_node.create_subscription(PathMsg, "/cosfly/expert/path", got["path"].append, LATCHED)
    tracker = launch("cosfly_policy", "tracker", params=tracker_params)
    # The bridge starts once the tracker listens, so step 0's answer can go out before this
    # node has matched the tracker's publisher (seen once under load: step 0 missing here,
    # though the bridge flew it). Match first, let the handshake settle, then start.
    matched = ros_node.spin_until(
        lambda: ros_node.count_publishers("/cosfly/tracker/output") > 0, timeout=60
    )
    assert matched, tracker.log()
    ros_node.spin_until(lambda: False, 0.5)
    bridge = launch(
        "cosfly_sim",
        "bridge",
        params={"suite": str(path), "episode": spec.episode_id, "wait_for_subscribers": 1},
    )
    ended = ros_node.spin_until(lambda: any(s.state != 0 for s in got["status"]), timeout=120)
    assert ended, bridge.log() + tracker.log()
    ros_node.spin_until(lambda: "ended (DONE)" in tracker.log(), timeout=5)

    outputs = got["out"]
    assert got["status"][-1].state == EpisodeStatus.DONE
    assert [o.step for o in outputs] == list(range(STEPS))  # exactly one per decision step
    decision_ns = [(5 * k + 4) * 500_000_000 for k in range(STEPS)]
    assert [_stamp_ns(o) for o in outputs] == decision_ns
    assert [_stamp_ns(c) for c in got["cmd"]] == decision_ns
    for out, cmd in zip(outputs, got["cmd"], strict=True):
        values = [*out.bbox, out.visibility, *out.action_chunk, *out.executed, out.latency_ms]
        assert all(math.isfinite(v) for v in values)
        assert out.horizon == 8 and len(out.action_chunk) == 32
        assert list(out.executed) == pytest.approx([cmd.dx, cmd.dy, cmd.dz, cmd.dyaw], abs=1e-6)
    log = bridge.log()
    assert f"accepted={STEPS} rejected=0" in log and "held=0" in log, log
    tlog = tracker.log()
    assert "HOLD" not in tlog, tlog
    assert f"{STEPS} decisions, 0 holds, policy latency p50" in tlog, tlog
    assert tracker.alive()
    return got


def test_closed_loop_with_servo(launch, ros_node, short_suite):
    got = _fly(launch, ros_node, short_suite, {"policy": "servo"})
    assert all(o.policy == "servo" for o in got["out"])
    # Servo moved the UAV (the loop really closed through the bridge's dynamics).
    poses = np.array([[p.pose.position.x, p.pose.position.y] for p in got["pose"]])
    assert np.linalg.norm(poses[-1] - poses[0]) > 0.5


def test_closed_loop_with_untrained_cosfly_vla(launch, ros_node, short_suite, tmp_path):
    # An untrained model of the tiny config, saved as a checkpoint here: the node's whole
    # loading path runs, and a decision stays cheap on a 2-core machine.
    from tracker_checkpoints import tiny_checkpoint

    checkpoint = tiny_checkpoint(tmp_path / "untrained")
    got = _fly(
        launch, ros_node, short_suite, {"policy": "cosfly-vla", "checkpoint": str(checkpoint)}
    )
    assert all(o.policy == "cosfly-vla" for o in got["out"])
    # An untrained model still answers with in-range boxes and visibilities.
    assert all(0.0 <= o.visibility <= 1.0 for o in got["out"])
    assert all(0.0 <= v <= 1000.0 for o in got["out"] for v in o.bbox)


def test_closed_loop_with_the_privileged_expert_reproduces_its_path(launch, ros_node, short_suite):
    got = _fly(launch, ros_node, short_suite, {"policy": "expert", "history_source": "predicted"})
    # Paired by stamp, not by arrival order: under load this node can match the pose
    # publisher after the bridge's first frames went out (seen in CI: the first five missing).
    planned = {
        _stamp_ns(p): (p.pose.position.x, p.pose.position.y, p.pose.position.z)
        for p in got["path"][-1].poses
    }
    assert len(got["pose"]) >= SHORT_FRAMES // 2
    stamps = [_stamp_ns(p) for p in got["pose"]]
    assert all(s in planned for s in stamps), stamps
    flown = np.array(
        [[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in got["pose"]]
    )
    np.testing.assert_allclose(flown, np.array([planned[s] for s in stamps]), atol=0.05)
    # The expert really moved: a hold would match a hovering plan too.
    assert np.linalg.norm(flown[-1, :2] - flown[0, :2]) > 0.5
