"""Message conversions: exact stamps, yaw <-> quaternion, images, paths, commands."""

from __future__ import annotations

import math

import numpy as np
import pytest
import rclpy  # noqa: E402,F401  (a missing ROS install must fail, not skip)

from cosfly_msgs.msg import EpisodeStatus  # noqa: E402
from cosfly_sim import bridge_core  # noqa: E402
from cosfly_sim import ros_convert as rc  # noqa: E402


@pytest.mark.parametrize("yaw", [0.0, 0.3, -1.2, math.pi / 2, 3.0, -3.0])
def test_yaw_quaternion_round_trip(yaw):
    q = rc.yaw_to_quaternion(yaw)
    assert math.isclose(sum(v * v for v in q), 1.0)
    assert math.isclose(rc.quaternion_to_yaw(*q), yaw, abs_tol=1e-12)
    pose = np.array([1.0, -2.0, 12.5, yaw])
    np.testing.assert_allclose(rc.pose4_from_msg(rc.pose_msg(pose)), pose, atol=1e-12)


def test_frame_stamps_are_exact_in_nanoseconds():
    for frame in range(0, 400):
        seconds = bridge_core.frame_stamp(frame)
        msg = rc.stamp_msg(seconds)
        assert rc.stamp_ns(msg) == bridge_core.to_ns(seconds) == frame * 500_000_000


def test_image_round_trip_rgb8():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (360, 640, 3), dtype=np.uint8)
    msg = rc.image_msg(rgb, 2.5)
    assert (msg.encoding, msg.width, msg.height, msg.step) == ("rgb8", 640, 360, 1920)
    assert msg.header.frame_id == "uav/camera_optical"
    np.testing.assert_array_equal(rc.rgb_from_image(msg), rgb)


def test_path_has_one_pose_per_frame_stamped_with_frame_times():
    poses = np.column_stack([np.arange(30.0), np.zeros(30), np.full(30, 12.0), np.zeros(30)])
    msg = rc.path_msg(poses, 0.5)
    assert msg.header.frame_id == "map" and len(msg.poses) == 30
    assert [rc.stamp_ns(p.header.stamp) for p in msg.poses] == [f * 500_000_000 for f in range(30)]
    assert msg.poses[7].pose.position.x == 7.0


def test_waypoint_round_trip_keeps_non_finite_values_for_the_validator():
    msg = rc.waypoint_msg(np.array([1.0, float("nan"), 0.5, -0.1]), 4.5)
    delta = rc.delta_from_msg(msg)
    assert np.isnan(delta[1]) and delta[0] == 1.0
    assert bridge_core.check_delta(delta).startswith("non-finite")


def test_status_constants_match_the_contract():
    assert (bridge_core.RUNNING, bridge_core.DONE, bridge_core.COLLISION, bridge_core.ABORTED) == (
        EpisodeStatus.RUNNING,
        EpisodeStatus.DONE,
        EpisodeStatus.COLLISION,
        EpisodeStatus.ABORTED,
    )


def test_expert_chunk_message_round_trip_feeds_the_expert_policy():
    from cosfly_policy.interface import Window
    from cosfly_sim.expert_policy import ExpertPolicy

    chunk = np.arange(32, dtype=np.float32).reshape(8, 4) / 10
    msg = rc.tracker_output_msg(7.0, 2, np.array([1, 2, 3, 4]), 1.0, chunk, chunk[0], "x", 0.0)
    window = Window(
        frames=np.zeros((0, 360, 640, 3), np.uint8),
        prompt="p",
        poses=np.zeros((0, 4)),
        boxes=np.zeros((0, 4)),
        visible=np.zeros(0, bool),
        privileged=rc.privileged_from_expert_chunk(msg),
    )
    prediction = ExpertPolicy().predict(window)
    np.testing.assert_allclose(prediction.chunk, chunk)
    np.testing.assert_array_equal(prediction.box, [1, 2, 3, 4])
    assert prediction.visibility == 1.0
