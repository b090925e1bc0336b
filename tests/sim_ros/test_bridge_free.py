"""Free-running mode and the external-vehicle mode through a running bridge."""

from __future__ import annotations

import numpy as np
import rclpy  # noqa: E402,F401  (a missing ROS install must fail, not skip)
from geometry_msgs.msg import PoseStamped  # noqa: E402
from rclpy.qos import qos_profile_sensor_data  # noqa: E402
from sim_ros_helpers import TINY_FRAMES, Collector, wait_for  # noqa: E402

from cosfly_msgs.msg import EpisodeStatus  # noqa: E402
from cosfly_sim import ros_convert as rc  # noqa: E402


def test_free_running_advances_without_commands_and_holds(launch, ros_node, tiny_suite):
    collect = Collector(ros_node, reliable_sensors=False, with_images=False)
    bridge = launch(
        "cosfly_sim",
        "bridge",
        params={
            "suite": str(tiny_suite.path),
            "episode": tiny_suite.episode_ids[0],
            "mode": "free",
            "realtime_factor": 8.0,
            "render": False,  # images are not what this test is about
            "wait_for_subscribers": 1,
        },
    )
    wait_for(ros_node, collect.ended, bridge, timeout=60)
    assert collect.status[-1].state == EpisodeStatus.DONE
    assert collect.status[-1].frame == TINY_FRAMES
    # No policy ran: every step was held, so the UAV never left its start pose.
    poses = np.array([rc.pose4_from_msg(p.pose) for p in collect.poses])
    assert len(poses) >= TINY_FRAMES - 2  # best-effort sensors may drop a frame
    assert np.abs(poses - poses[0]).max() < 1e-6
    # /clock ran forward in between frames, not only at frame stamps.
    clock = [rc.stamp_ns(c.clock) for c in collect.clock]
    assert clock == sorted(clock) and len(set(clock)) > TINY_FRAMES
    log = bridge.log()
    assert "no command for step 0" in log and f"held={TINY_FRAMES // 5 - 1}" in log


def test_external_vehicle_renders_at_the_reported_pose(launch, ros_node, tiny_suite):
    collect = Collector(ros_node, reliable_sensors=False)
    rendered = []
    ros_node.create_subscription(
        PoseStamped, "/cosfly/sim/render_pose", rendered.append, qos_profile_sensor_data
    )
    pose_pub = ros_node.create_publisher(PoseStamped, "/cosfly/uav/pose", qos_profile_sensor_data)
    spec = tiny_suite.specs[0]
    x, y, z, yaw = spec.start_pose
    vehicle = np.array([x + 3.0, y - 2.0, z + 1.0, yaw])
    bridge = launch(
        "cosfly_sim",
        "bridge",
        params={
            "suite": str(tiny_suite.path),
            "episode": spec.episode_id,
            "vehicle": "external",
            "realtime_factor": 8.0,
            "wait_for_subscribers": 1,
        },
    )
    timer = ros_node.create_timer(0.05, lambda: pose_pub.publish(rc.pose_stamped_msg(vehicle, 0.0)))
    wait_for(ros_node, collect.ended, bridge, timeout=60)
    ros_node.spin_until(lambda: False, timeout=0.3)  # frames may trail the final status
    timer.cancel()
    assert collect.status[-1].state == EpisodeStatus.DONE
    assert len(collect.truth) >= TINY_FRAMES - 2
    frames = collect.truth_frames()
    assert frames == sorted(frames) and frames[-1] == TINY_FRAMES - 1
    # Only our vehicle publishes the pose: the bridge renders at it and does not echo it.
    assert all(np.allclose(rc.pose4_from_msg(p.pose), vehicle) for p in collect.poses)
    assert ros_node.count_publishers("/cosfly/uav/pose") == 1
    assert rendered and all(np.allclose(rc.pose4_from_msg(p.pose), vehicle) for p in rendered)
    assert all(rc.stamp_ns(p.header.stamp) % 500_000_000 == 0 for p in rendered)  # frame stamps
    # The truth distance is measured from the camera on the reported pose.
    truth = collect.truth[-1]
    target = np.array([truth.pose.position.x, truth.pose.position.y, truth.pose.position.z])
    assert abs(truth.distance - np.linalg.norm(target - vehicle[:3])) < 2.0
    assert ros_node.count_subscribers("/cosfly/cmd/waypoint") == 0
