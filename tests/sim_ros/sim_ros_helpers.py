"""Helpers for the sim bridge tests: short test episodes, a broken suite, a topic collector."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

SHORT_FRAMES = 30  # 6 decision steps of frames: the pre-roll plus 5 executed steps
TINY_FRAMES = 15  # the pre-roll plus 2 executed steps


@dataclass
class ShortSuite:
    path: Path
    episode_ids: list[str]
    specs: list = field(default_factory=list)


def short_specs(count: int) -> list:
    """``count`` graded 30-frame downtown episodes, generated like the suites' (cheap: no
    rendering, one small map)."""
    from cosfly_sim.env import TrackingEnv
    from cosfly_sim.generation import grade_candidate

    env = TrackingEnv(render=False)
    specs = []
    try:
        for seed in range(20):
            graded = grade_candidate(env, "seen-test", "downtown", 1, seed, SHORT_FRAMES)
            if graded.spec is not None:
                specs.append(graded.spec)
            if len(specs) == count:
                return specs
    finally:
        env.close()
    raise RuntimeError(f"only {len(specs)} usable short episodes in 20 candidates")


def cut_spec(spec, frames: int):
    """A copy of ``spec`` with ``frames`` planned frames (its expert path cut to match: the
    expert's rollout does not depend on the planned length)."""
    data = spec.to_dict()
    data["planned_frames"] = frames
    if data.get("expert_path") is not None:
        data["expert_path"] = data["expert_path"][:frames]
    return type(spec).from_dict(data)


def write_broken_suite(path: Path, spec) -> Path:
    """A suite file whose first episode has a non-numeric target speed."""
    from cosfly_sim.suites import SUITE_VERSION, Suite

    Suite("broken-test", SUITE_VERSION, [spec]).save(path)
    data = json.loads(path.read_text())
    data["episodes"][0]["target_speed"] = "fast"
    path.write_text(json.dumps(data))
    return path


class Collector:
    """Subscribes (in the test's node) to everything the bridge publishes and keeps it."""

    def __init__(self, node, reliable_sensors: bool = True, with_images: bool = True):
        from cosfly_sim.bridge_node import LATCHED_1, RELIABLE_10
        from geometry_msgs.msg import PoseStamped
        from nav_msgs.msg import Path as PathMsg
        from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import CameraInfo, Image
        from std_msgs.msg import String

        from cosfly_msgs.msg import EpisodeStatus, TargetTruth, TrackerOutput

        # A best-effort reader matches both the lockstep (reliable) and free (sensor) QoS;
        # the lockstep tests use reliable readers to count every frame.
        sensor = (
            QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
            if reliable_sensors
            else qos_profile_sensor_data
        )
        self.images, self.infos, self.poses, self.truth = [], [], [], []
        self.status, self.paths, self.prompts, self.outputs, self.clock = [], [], [], [], []
        if with_images:
            node.create_subscription(Image, "/cosfly/camera/image_raw", self.images.append, sensor)
        node.create_subscription(
            CameraInfo, "/cosfly/camera/camera_info", self.infos.append, sensor
        )
        node.create_subscription(PoseStamped, "/cosfly/uav/pose", self.poses.append, sensor)
        node.create_subscription(TargetTruth, "/cosfly/target/truth", self.truth.append, sensor)
        node.create_subscription(
            EpisodeStatus, "/cosfly/episode/status", self.status.append, RELIABLE_10
        )
        node.create_subscription(PathMsg, "/cosfly/expert/path", self.paths.append, LATCHED_1)
        node.create_subscription(String, "/cosfly/task/prompt", self.prompts.append, LATCHED_1)
        node.create_subscription(
            TrackerOutput, "/cosfly/tracker/output", self.outputs.append, RELIABLE_10
        )
        node.create_subscription(Clock, "/clock", self.clock.append, RELIABLE_10)

    def ended(self) -> bool:
        return any(s.state != 0 for s in self.status)

    def truth_frames(self) -> list[int]:
        return [t.frame for t in self.truth]


def wait_for(node, predicate, *processes, timeout: float = 30.0) -> None:
    """Spin ``node`` until ``predicate()``; fail at once (with the logs) if a process died."""
    ok = node.spin_until(lambda: predicate() or not all(p.alive() for p in processes), timeout)
    logs = "\n".join(p.log() for p in processes)
    assert all(p.alive() for p in processes), "a node died:\n" + logs
    assert ok, f"timed out after {timeout} s:\n" + logs
