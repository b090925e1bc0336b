"""Bad input through a running bridge: the test node is the policy. NaN and out-of-limit
deltas are rejected (logged, the UAV holds), stale commands are ignored and counted, a
reset to an unknown episode answers ok=false, and the node stays up throughout."""

from __future__ import annotations

import numpy as np
import rclpy  # noqa: E402,F401  (a missing ROS install must fail, not skip)
from cosfly_sim.bridge_node import RELIABLE_10, SERVICE_RESET, TOPIC_CMD  # noqa: E402
from sim_ros_helpers import Collector, wait_for, write_broken_suite  # noqa: E402

from cosfly_msgs.msg import EpisodeStatus, WaypointDelta  # noqa: E402
from cosfly_msgs.srv import ResetEpisode  # noqa: E402
from cosfly_sim import ros_convert as rc  # noqa: E402


def test_bad_commands_stale_steps_and_unknown_reset(launch, ros_node, short_suite, tmp_path):
    collect = Collector(ros_node)
    cmd = ros_node.create_publisher(WaypointDelta, TOPIC_CMD, RELIABLE_10)
    reset = ros_node.create_client(ResetEpisode, SERVICE_RESET)
    first, second = short_suite.episode_ids
    bridge = launch(
        "cosfly_sim",
        "bridge",
        params={
            "suite": str(short_suite.path),
            "episode": first,
            "wait_for_subscribers": 1,
            "expert_chunk": "off",
        },
    )

    def wait_frames(n: int) -> None:
        wait_for(ros_node, lambda: len(collect.truth) >= n, bridge)

    def send(stamp_s: float, *delta: float) -> None:
        cmd.publish(rc.waypoint_msg(np.array(delta, dtype=np.float64), stamp_s))

    def pose_x(frame: int) -> float:
        return collect.poses[frame].pose.position.x

    wait_frames(5)
    hover = rc.pose4_from_msg(collect.poses[4].pose)

    # NaN for step 0 (decision time 2.0 s): rejected and logged, frames 5..9 hold.
    send(2.0, 1.0, float("nan"), 0.0, 0.0)
    wait_frames(10)
    assert "rejected command for step 0: non-finite" in bridge.log()
    for frame in range(5, 10):
        np.testing.assert_allclose(rc.pose4_from_msg(collect.poses[frame].pose), hover, atol=1e-6)

    # Stale: step 0 again. Ignored and counted; the bridge still waits for step 1.
    send(2.0, 1.0, 0.0, 0.0, 0.0)
    wait_for(ros_node, lambda: "1 stale so far" in bridge.log(), bridge, timeout=5)
    ros_node.spin_until(lambda: False, timeout=0.5)
    assert len(collect.truth) == 10

    # Out of limits for step 1 (4.5 s): rejected, hold.
    send(4.5, 40.0, 0.0, 0.0, 0.0)
    wait_frames(15)
    assert "rejected command for step 1: horizontal step" in bridge.log()
    assert abs(pose_x(14) - hover[0]) < 1e-6

    # Reset to an unknown episode: ok=false with a message; the episode keeps running.
    assert reset.wait_for_service(timeout_sec=5)
    future = reset.call_async(ResetEpisode.Request(suite="", episode_id="no-such-episode"))
    assert ros_node.spin_until(future.done, timeout=5)
    answer = future.result()
    assert not answer.ok and "no-such-episode" in answer.message

    # Reset to an invalid suite file: ok=false naming the episode and field.
    broken = write_broken_suite(tmp_path / "broken.json", short_suite.specs[0])
    future = reset.call_async(ResetEpisode.Request(suite=str(broken), episode_id=first))
    assert ros_node.spin_until(future.done, timeout=10)
    answer = future.result()
    assert not answer.ok and first in answer.message and "target_speed" in answer.message

    # A valid command still flies.
    send(7.0, 2.0, 0.0, 0.0, 0.0)
    wait_frames(20)
    assert pose_x(19) - hover[0] > 0.5

    # Reset to a known episode: the running one ends ABORTED, the new one starts at frame 0.
    future = reset.call_async(ResetEpisode.Request(suite="", episode_id=second))
    wait_for(ros_node, future.done, bridge, timeout=10)
    assert future.result().ok, future.result().message
    wait_for(ros_node, lambda: any(s.episode_id == second for s in collect.status), bridge)
    states = [(s.episode_id, s.state) for s in collect.status]
    assert (first, EpisodeStatus.ABORTED) in states
    assert states[-1] == (second, EpisodeStatus.RUNNING)
    wait_frames(25)
    assert collect.truth_frames()[20:25] == [0, 1, 2, 3, 4]

    log = bridge.log()
    assert "ended: ABORTED (reset requested)" in log and "rejected=2 stale=1" in log
    assert bridge.alive()

    # Shutting down mid-episode reports it ABORTED and exits cleanly.
    assert bridge.stop() == 0
    ros_node.spin_until(lambda: collect.status[-1].state == EpisodeStatus.ABORTED, timeout=3)
    assert (collect.status[-1].episode_id, collect.status[-1].state) == (
        second,
        EpisodeStatus.ABORTED,
    )
