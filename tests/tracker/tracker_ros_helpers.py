"""Test-side publisher/listener for a running tracker node: one helper object that plays
the simulator (frames, poses, truth, prompt, status) and collects the tracker's outputs."""

from __future__ import annotations

import math

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image
from std_msgs.msg import Header, String
from visualization_msgs.msg import ImageMarker

from cosfly_msgs.msg import EpisodeStatus, TargetTruth, TrackerOutput, WaypointDelta

W, H = 640, 360
FRAME_NS = 500_000_000
PROMPT = "Follow the pedestrian in the red jacket and dark trousers."

RELIABLE = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
LATCHED = QoSProfile(
    depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL
)


def header(frame: int, frame_id: str = "map") -> Header:
    ns = frame * FRAME_NS
    return Header(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=frame_id)


def stamp_ns(msg) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


class FakeSim:
    """Publishes like the sim bridge (reliable sensors, latched prompt) and records the
    tracker's TrackerOutput, WaypointDelta and ImageMarker messages."""

    def __init__(self, node):
        self.node = node
        self.pub_image = node.create_publisher(Image, "/cosfly/camera/image_raw", RELIABLE)
        self.pub_pose = node.create_publisher(PoseStamped, "/cosfly/uav/pose", RELIABLE)
        self.pub_truth = node.create_publisher(TargetTruth, "/cosfly/target/truth", RELIABLE)
        self.pub_prompt = node.create_publisher(String, "/cosfly/task/prompt", LATCHED)
        self.pub_status = node.create_publisher(EpisodeStatus, "/cosfly/episode/status", RELIABLE)
        self.outputs: list[TrackerOutput] = []
        self.commands: list[WaypointDelta] = []
        self.markers: list[ImageMarker] = []
        self.sub_output = node.create_subscription(
            TrackerOutput, "/cosfly/tracker/output", self.outputs.append, RELIABLE
        )
        self.sub_command = node.create_subscription(
            WaypointDelta, "/cosfly/cmd/waypoint", self.commands.append, RELIABLE
        )
        node.create_subscription(ImageMarker, "/cosfly/viz/boxes", self.markers.append, RELIABLE)

    def wait_for_tracker(self, timeout: float = 60.0) -> bool:
        """Until the tracker's subscriptions and publishers have matched ours, both ways:
        a reader that matches the tracker's writer late never sees its first outputs."""
        pubs = (self.pub_image, self.pub_pose, self.pub_truth, self.pub_status)
        subs = (self.sub_output, self.sub_command)
        return self.node.spin_until(
            lambda: (
                all(p.get_subscription_count() > 0 for p in pubs)
                and all(s.get_publisher_count() > 0 for s in subs)
            ),
            timeout,
        )

    def handshake(self, episode_id: str, tries: int = 10, wait_s: float = 4.0) -> bool:
        """Fly a throwaway episode until the tracker answers on both output topics, then
        start ``episode_id`` with empty output lists.

        Matching counts only show our side of each reader/writer pair; the tracker's side
        can lag on a loaded machine, and a sample sent before it matches is lost (volatile
        QoS). One answered step proves the inputs reach it and its outputs reach us."""
        answered = False
        for k in range(100, 100 + tries):  # step numbers no test decides (logs stay clear)
            self.status("handshake", planned=1000)
            self.step(k)
            if self.node.spin_until(lambda: self.outputs and self.commands, wait_s):
                answered = True
                break
        self.status(episode_id)
        self.spin(1.5)  # past grace_s: nothing of the throwaway episode is still pending
        self.outputs.clear()
        self.commands.clear()
        self.markers.clear()
        return answered

    def spin(self, seconds: float) -> None:
        self.node.spin_until(lambda: False, seconds)

    def prompt(self, text: str) -> None:
        self.pub_prompt.publish(String(data=text))

    def status(
        self, episode_id: str, state: int = 0, step: int = 0, frame: int = 0, planned: int = 60
    ) -> None:
        msg = EpisodeStatus(header=header(frame), episode_id=episode_id, suite="test")
        msg.state, msg.step, msg.frame, msg.planned_frames = state, step, frame, planned
        self.pub_status.publish(msg)

    def image(self, f: int, width=W, height=H, encoding="rgb8", step=None) -> None:
        step = width * 3 if step is None else step
        msg = Image(header=header(f, "uav/camera_optical"), width=width, height=height)
        msg.encoding, msg.step = encoding, step
        msg.data = np.full(step * height, f % 256, np.uint8).tobytes()
        self.pub_image.publish(msg)

    def pose(self, f: int, x: float | None = None) -> None:
        msg = PoseStamped(header=header(f))
        msg.pose.position.x = float(f) if x is None else x
        msg.pose.position.z = 20.0
        msg.pose.orientation.w = 1.0
        self.pub_pose.publish(msg)

    def truth(self, f: int, bbox=(450.0, 400.0, 470.0, 460.0), visible=True) -> None:
        msg = TargetTruth(header=header(f), frame=f, visible=visible, in_view=True)
        msg.vis_frac, msg.distance = 1.0, 28.0
        msg.bbox = [float(v) for v in bbox]
        msg.pose.orientation.w = 1.0
        self.pub_truth.publish(msg)

    def frame(
        self,
        f: int,
        *,
        image: dict | None = None,
        pose_x: float | None = None,
        skip_image: bool = False,
    ) -> None:
        if not skip_image:
            self.image(f, **(image or {}))
        self.truth(f)
        self.pose(f, pose_x)

    def step(self, k: int, bad_frame: int | None = None, **bad) -> None:
        for f in range(5 * k, 5 * k + 5):
            self.frame(f, **(bad if f == bad_frame else {}))

    def wait_outputs(self, n: int, timeout: float = 20.0) -> bool:
        return self.node.spin_until(
            lambda: len(self.outputs) >= n and len(self.commands) >= n, timeout
        )


def assert_finite_output(out: TrackerOutput) -> None:
    values = [*out.bbox, out.visibility, *out.action_chunk, *out.executed, out.latency_ms]
    assert all(math.isfinite(v) for v in values), out
    assert out.horizon == 8 and len(out.action_chunk) == 32


def assert_hold(out: TrackerOutput, cmd: WaypointDelta) -> None:
    assert_finite_output(out)
    assert out.visibility == 0.0
    assert list(out.executed) == [0.0] * 4
    assert (cmd.dx, cmd.dy, cmd.dz, cmd.dyaw) == (0.0, 0.0, 0.0, 0.0)
    assert stamp_ns(cmd) == stamp_ns(out)
