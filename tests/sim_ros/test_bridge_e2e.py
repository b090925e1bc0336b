"""End to end through DDS: the bridge and the expert node as separate processes close the
loop in lockstep for a short episode run twice in sequence; every frame, truth, pose and
status arrives, and the rerun reproduces the first run exactly."""

from __future__ import annotations

import numpy as np
import rclpy  # noqa: E402,F401  (a missing ROS install must fail, not skip)
from sim_ros_helpers import SHORT_FRAMES, Collector, wait_for  # noqa: E402

from cosfly_msgs.msg import EpisodeStatus  # noqa: E402
from cosfly_sim import ros_convert as rc  # noqa: E402

F = SHORT_FRAMES
STEPS = F // 5 - 1


def test_lockstep_episodes_through_dds_with_the_expert(launch, ros_node, short_suite):
    collect = Collector(ros_node)
    spec = short_suite.specs[0]
    # The expert first, and its output matched by this node's reader before the episode
    # starts: on a loaded machine discovery can take longer than the first decisions, and
    # a reliable reader that matches late never sees what was published before.
    expert = launch("cosfly_sim", "expert")
    wait_for(ros_node, lambda: ros_node.count_publishers("/cosfly/tracker/output") > 0, expert,
             timeout=60)  # fmt: skip
    bridge = launch(
        "cosfly_sim",
        "bridge",
        params={
            "suite": str(short_suite.path),
            "episode": f"{spec.episode_id},{spec.episode_id}",  # the same episode twice
            "wait_for_subscribers": 1,
        },
    )
    wait_for(
        ros_node, lambda: sum(s.state != 0 for s in collect.status) == 2, bridge, expert, timeout=90
    )
    # Topics are independent streams: the final status may overtake the last frames.
    ros_node.spin_until(
        lambda: (
            min(len(collect.truth), len(collect.images), len(collect.poses)) >= 2 * F
            and len(collect.outputs) >= 2 * STEPS
        ),
        timeout=5,
    )

    frames = list(range(F))
    stamps = [f * 500_000_000 for f in frames]
    assert collect.truth_frames() == frames + frames
    assert [rc.stamp_ns(t.header.stamp) for t in collect.truth] == stamps + stamps
    assert [rc.stamp_ns(m.header.stamp) for m in collect.images] == stamps + stamps
    assert [rc.stamp_ns(m.header.stamp) for m in collect.poses] == stamps + stamps
    assert len(collect.infos) == 2 * F and collect.infos[0].k[0] > 0
    image = collect.images[7]
    assert (image.encoding, image.width, image.height) == ("rgb8", 640, 360)
    assert image.header.frame_id == "uav/camera_optical"
    assert rc.rgb_from_image(image).std() > 5.0  # a rendered street, not a blank frame
    assert collect.poses[0].header.frame_id == "map"

    # Status: start, after every step, the last one DONE; per episode.
    per_run = [(0, 0, EpisodeStatus.RUNNING)]
    per_run += [(5 * (k + 2), k + 1, EpisodeStatus.RUNNING) for k in range(STEPS - 1)]
    per_run += [(F, STEPS, EpisodeStatus.DONE)]
    assert [(s.frame, s.step, s.state) for s in collect.status] == per_run + per_run
    first = collect.status[0]
    assert (first.episode_id, first.suite, first.planned_frames, first.difficulty) == (
        spec.episode_id,
        spec.suite,
        F,
        spec.difficulty,
    )

    # The expert path: once per episode, one pose per planned frame, frame stamps.
    assert len(collect.paths) == 2
    assert [rc.stamp_ns(p.header.stamp) for p in collect.paths[0].poses] == stamps
    assert collect.prompts and collect.prompts[-1].data == spec.prompt

    # The expert node answered every decision of both runs, stamped with the decision time.
    outputs = collect.outputs
    assert [o.step for o in outputs] == list(range(STEPS)) * 2
    decision_stamps = [stamps[5 * k + 4] for k in range(STEPS)]
    assert [rc.stamp_ns(o.header.stamp) for o in outputs] == decision_stamps * 2
    assert all(
        o.policy == "expert" and o.horizon == 8 and len(o.action_chunk) == 32 for o in outputs
    )

    # The loop really closed: flying the expert's answers reproduces the expert rollout...
    flown = np.array([rc.pose4_from_msg(p.pose) for p in collect.poses])
    planned = np.array([rc.pose4_from_msg(p.pose) for p in collect.paths[0].poses])
    assert np.linalg.norm(flown[F - 1, :3] - flown[0, :3]) > 1.0
    np.testing.assert_allclose(flown[:F, :3], planned[:, :3], atol=0.05)
    # ... and the rerun is the same episode, frame for frame.
    np.testing.assert_allclose(flown[F:], flown[:F], atol=1e-9)
    truth = np.array([[t.vis_frac, t.distance, *t.bbox] for t in collect.truth])
    np.testing.assert_allclose(truth[F:], truth[:F], atol=1e-5)

    log = bridge.log()
    assert log.count("ended: DONE") == 2 and f"accepted={STEPS} rejected=0" in log
    assert bridge.alive() and expert.alive()
