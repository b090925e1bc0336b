"""The recorder as a real node process: SIGKILL mid-episode, closed segments, recovery."""

from __future__ import annotations

import shutil
import signal
import subprocess
import time
import uuid
from collections import Counter

import numpy as np
import pytest

from cosfly_eval import bag_io

EP_A_FRAMES = 6
EP_B_FRAMES = 8


@pytest.fixture(autouse=True)
def _show_node_logs(tmp_path):
    """Print the recorder logs at teardown: pytest shows them only when a test fails."""
    yield
    for log in sorted(tmp_path.glob("*.log")):
        print(f"----- {log.name}\n{log.read_text(errors='replace')[-4000:]}")


def _qos(kind: str):
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data

    if kind == "best_effort":
        return qos_profile_sensor_data
    if kind == "latched":
        return QoSProfile(
            depth=1,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL,
        )
    return QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)


class Graph:
    """Publishers like the sim bridge in lockstep (sensors reliable), plus a best-effort
    camera_info (as in free-running mode) so the recorder has to adapt its QoS."""

    def __init__(self, node):
        from geometry_msgs.msg import PoseStamped
        from nav_msgs.msg import Path
        from sensor_msgs.msg import CameraInfo, Image
        from std_msgs.msg import String
        from visualization_msgs.msg import ImageMarker

        from cosfly_msgs.msg import EpisodeStatus, TargetTruth, TrackerOutput, WaypointDelta

        self.node = node
        spec = {
            "/cosfly/camera/image_raw": (Image, "reliable"),
            "/cosfly/camera/camera_info": (CameraInfo, "best_effort"),
            "/cosfly/uav/pose": (PoseStamped, "reliable"),
            "/cosfly/target/truth": (TargetTruth, "reliable"),
            "/cosfly/task/prompt": (String, "latched"),
            "/cosfly/tracker/output": (TrackerOutput, "reliable"),
            "/cosfly/cmd/waypoint": (WaypointDelta, "reliable"),
            "/cosfly/episode/status": (EpisodeStatus, "reliable"),
            "/cosfly/expert/path": (Path, "latched"),
            "/cosfly/viz/boxes": (ImageMarker, "reliable"),
        }
        self.pubs = {
            t: node.create_publisher(cls, t, _qos(kind)) for t, (cls, kind) in spec.items()
        }
        self.types = {t: cls for t, (cls, _) in spec.items()}
        self.sent: Counter = Counter()
        rng = np.random.default_rng(1)
        self.pixels = rng.integers(0, 255, (360, 640, 3), dtype=np.uint8)
        self.image = Image(height=360, width=640, encoding="rgb8", step=640 * 3)
        self.image.data = self.pixels.tobytes()

    def publish(self, topic: str, msg=None) -> None:
        self.pubs[topic].publish(msg if msg is not None else self.types[topic]())
        self.sent[topic] += 1

    def status(self, episode_id: str, frame: int, state: int = 0) -> None:
        msg = self.types["/cosfly/episode/status"](
            episode_id=episode_id, suite="seen-test", planned_frames=10, frame=frame, state=state
        )
        self.publish("/cosfly/episode/status", msg)

    def frame(self, f: int) -> None:
        self.image.header.stamp.sec = f
        self.publish("/cosfly/camera/image_raw", self.image)
        for topic in ("/cosfly/camera/camera_info", "/cosfly/uav/pose"):
            self.publish(topic)
        truth = self.types["/cosfly/target/truth"](
            frame=f, visible=True, vis_frac=1.0, distance=28.0
        )
        self.publish("/cosfly/target/truth", truth)
        if f % 5 == 4:
            for topic in ("/cosfly/tracker/output", "/cosfly/cmd/waypoint", "/cosfly/viz/boxes"):
                self.publish(topic)
        self.node.spin_until(lambda: False, timeout=0.03)

    def wait_matched(self, recorder_name: str, timeout: float = 30.0) -> bool:
        """Until the recorder named ``recorder_name`` subscribes every topic with a QoS that
        matches our publisher (a recorder killed by an earlier test may still be counted
        by DDS for a while, so the subscription count alone is not enough)."""
        from rclpy.qos import ReliabilityPolicy

        def matched() -> bool:
            for topic, pub in self.pubs.items():
                ours = [
                    i
                    for i in self.node.get_subscriptions_info_by_topic(topic)
                    if i.node_name == recorder_name
                ]
                best_effort = pub.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
                if not any(
                    not best_effort or i.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
                    for i in ours
                ):
                    return False
            return True

        return self.node.spin_until(matched, timeout)


def _fly(node, launch, out, **params):
    """Start the recorder, fly episode a to its end and episode b half-way; return the graph."""
    graph = Graph(node)
    path = graph.types["/cosfly/expert/path"]()
    path.header.frame_id = "map"
    graph.publish("/cosfly/expert/path", path)  # latched, before the recorder exists
    graph.publish(
        "/cosfly/task/prompt", graph.types["/cosfly/task/prompt"](data="follow the person")
    )
    name = f"recorder_{uuid.uuid4().hex[:8]}"
    rec = launch(
        "cosfly_eval",
        "recorder",
        "--ros-args",
        "-r",
        f"__node:={name}",
        params=dict(output=str(out), flush_seconds=0.25, end_grace_seconds=0.3, **params),
    )
    assert graph.wait_matched(name), rec.log()
    graph.status("ep-a", 0)
    for f in range(EP_A_FRAMES):
        graph.frame(f)
    graph.status("ep-a", EP_A_FRAMES, state=1)  # DONE
    node.spin_until(lambda: False, timeout=0.8)  # past the end grace
    graph.status("ep-b", 0)
    for f in range(EP_B_FRAMES):
        graph.frame(f)
    node.spin_until(lambda: False, timeout=0.8)  # a few flush periods
    return graph, rec


def _wait_flushed(out, tmp_path, frames: int, timeout: float = 20.0) -> None:
    """Until episode b's segments (closed ones, and the open one as recovery would read it)
    hold ``frames`` truths on disk: a loaded machine may delay the recorder, and what is
    tested is that nothing that reached the disk is lost."""
    from cosfly_eval.recovery import recover

    deadline = time.monotonic() + timeout
    for attempt in range(1000):
        closed = bag_io.find_bags(out / "ep-b") if (out / "ep-b").exists() else []
        have = sum(
            1 for b in closed for m in bag_io.iter_messages(b, topics=["/cosfly/target/truth"])
        )
        for seg in bag_io.find_unclosed(out / "ep-b") if (out / "ep-b").exists() else []:
            probe = tmp_path / f"probe{attempt}"
            have += recover(seg, out=probe).topics.get("/cosfly/target/truth", 0)
            shutil.rmtree(probe, ignore_errors=True)
        if have >= frames:
            return
        if time.monotonic() > deadline:
            raise AssertionError(
                f"episode b's segments hold {have} of {frames} truths after {timeout} s"
            )
        time.sleep(0.3)


def _read_counts(out) -> Counter:
    return Counter(m.topic for m in bag_io.iter_messages(out))


@pytest.mark.parametrize("storage,image_format", [("mcap", "raw"), ("sqlite3", "jpeg")])
def test_sigkill_mid_episode_loses_nothing_that_was_flushed(
    ros_node, launch, tmp_path, storage, image_format
):
    out = tmp_path / "rec"
    graph, rec = _fly(ros_node, launch, out, storage=storage, image_format=image_format)
    _wait_flushed(out, tmp_path, EP_B_FRAMES)
    assert rec.alive(), rec.log()
    rec.stop(signal.SIGKILL)

    # Every closed segment reads back on its own; episode a is complete in its folder.
    closed = bag_io.find_bags(out)
    assert closed, rec.log()
    for bag in closed:
        assert bag_io.bag_info(bag)["message_count"] > 0
        list(bag_io.iter_messages(bag))
    ep_a = _read_counts(out / "ep-a")
    assert ep_a["/cosfly/target/truth"] == EP_A_FRAMES
    assert ep_a["/cosfly/episode/status"] == 2
    assert (
        ep_a["/cosfly/expert/path"] == 1 and ep_a["/cosfly/task/prompt"] == 1
    )  # latched, delivered late

    # Episode b's segment was open: no reader takes it until it is recovered.
    (open_seg,) = bag_io.find_unclosed(out)
    assert open_seg.parent.name == "ep-b"
    done = subprocess.run(
        ["ros2", "run", "cosfly_eval", "cosfly-bag", "recover", str(out)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stderr
    assert "recovered" in done.stdout
    assert bag_io.find_unclosed(out) == []

    image_topic = "/cosfly/camera/image_raw" + ("/compressed" if image_format == "jpeg" else "")
    ep_b = _read_counts(out / "ep-b")
    assert ep_b["/cosfly/target/truth"] == EP_B_FRAMES
    assert ep_b[image_topic] == EP_B_FRAMES

    # Across everything: each reliable message exactly once; best-effort camera_info mostly.
    got = _read_counts(out)
    got["/cosfly/camera/image_raw"] = got.pop(image_topic)
    for topic, sent in graph.sent.items():
        if topic == "/cosfly/camera/camera_info":
            assert 0 < got[topic] <= sent
        else:
            assert got[topic] == sent, topic

    last = [m for m in bag_io.iter_messages(out / "ep-b", topics=[image_topic])][-1]
    if image_format == "jpeg":
        import cv2

        bgr = cv2.imdecode(np.asarray(last.msg.data, np.uint8), cv2.IMREAD_COLOR)
        assert bgr.shape == (360, 640, 3)
        assert np.abs(bgr[..., ::-1].astype(int) - graph.pixels).mean() < 60  # noise JPEGs badly
    else:
        np.testing.assert_array_equal(last.msg.data.reshape(360, 640, 3), graph.pixels)
    assert last.msg.header.stamp.sec == EP_B_FRAMES - 1


def test_clean_shutdown_closes_every_segment(ros_node, launch, tmp_path):
    out = tmp_path / "rec"
    graph, rec = _fly(ros_node, launch, out, segment_seconds=0.5)
    for f in range(EP_B_FRAMES, EP_B_FRAMES + 8):  # episode b goes on for ~0.8 s more
        graph.frame(f)
        ros_node.spin_until(lambda: False, timeout=0.07)
    ros_node.spin_until(lambda: False, timeout=0.3)
    _wait_flushed(out, tmp_path, EP_B_FRAMES + 8)
    assert rec.stop(signal.SIGINT) == 0, rec.log()
    assert bag_io.find_unclosed(out) == [], rec.log()
    assert len(list((out / "ep-b").glob("seg-*"))) >= 2, rec.log()  # rotated by segment_seconds
    got = _read_counts(out)
    for topic in ("/cosfly/target/truth", "/cosfly/camera/image_raw", "/cosfly/episode/status"):
        assert got[topic] == graph.sent[topic], (topic, rec.log())
