"""Synthetic contract bags from plain series, for tests and benchmarks.

Written with ``rosbags``' own ``Writer`` (not the recorder), so evaluator tests read bags
from an independent writer. The messages follow the sim bridge's timing (sim-api):
frame f has stamp t0 + 0.5 f; the start status (``frame=0, step=0``, stamp t0) comes before
the pre-roll frames 0..4, one status after every decision step k >= 1 (stamp of frame
5k+4, ``frame=5k+5, step=k``) and a terminal one (stamp of the last frame); the expert path once at the start, one pose
per planned frame with that frame's stamp.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from cosfly_sim.limits import FRAME_DT, FRAMES_PER_STEP, IMAGE_HEIGHT, IMAGE_WIDTH
from cosfly_sim.topics import (
    TOPIC_IMAGE,
    TOPIC_OUTPUT,
    TOPIC_PATH,
    TOPIC_POSE,
    TOPIC_STATUS,
    TOPIC_TRUTH,
)
from rosbags.rosbag2 import StoragePlugin, Writer

from cosfly_eval.bag_io import ROSBAG2_VERSION, contract_typestore
from cosfly_eval.episodes import (
    COLLISION,
    DONE,
    RUNNING,
)
from cosfly_eval.metrics import steps_touched

TYPES = {
    TOPIC_STATUS: "cosfly_msgs/msg/EpisodeStatus",
    TOPIC_TRUTH: "cosfly_msgs/msg/TargetTruth",
    TOPIC_POSE: "geometry_msgs/msg/PoseStamped",
    TOPIC_PATH: "nav_msgs/msg/Path",
    TOPIC_OUTPUT: "cosfly_msgs/msg/TrackerOutput",
    TOPIC_IMAGE: "sensor_msgs/msg/Image",
}


@dataclass
class SynthEpisode:
    """One episode's series. Per executed frame (n): visible, optionally vis_frac (default
    1.0 visible / 0.2 not), distance (default 28), in_view (default True), uav_xyz (default
    origin). expert_xyz (F, 3) defaults to the origin. state None = never ended."""

    episode_id: str
    visible: Sequence[bool]
    planned_frames: int = 180
    vis_frac: Sequence[float] | None = None
    distance: Sequence[float] | None = None
    in_view: Sequence[bool] | None = None
    uav_xyz: np.ndarray | None = None
    target_xy: np.ndarray | None = None  # (n, 2), default (0, 28)
    expert_xyz: np.ndarray | None = None
    steps: int | None = None  # default: the steps the frames cover
    state: int | None = DONE
    suite: str = "seen-test"
    difficulty: str = "Easy"
    occ_rate: float = 0.0
    map_family: str = "downtown"
    map_seed: int = 1
    policy: str = "expert"
    t0: float = 0.0  # sim time of frame 0, s
    images: bool = False
    extra: dict[str, Any] = field(default_factory=dict)

    def arrays(self) -> dict[str, np.ndarray]:
        n = len(self.visible)
        vis = np.asarray(self.visible, dtype=bool)
        return {
            "visible": vis,
            "vis_frac": np.asarray(self.vis_frac, float)
            if self.vis_frac is not None
            else np.where(vis, 1.0, 0.2),
            "distance": np.asarray(self.distance, float)
            if self.distance is not None
            else np.full(n, 28.0),
            "in_view": np.asarray(self.in_view, bool)
            if self.in_view is not None
            else np.ones(n, bool),
            "uav": np.asarray(self.uav_xyz, float)
            if self.uav_xyz is not None
            else np.zeros((n, 3)),
            "target": np.asarray(self.target_xy, float)
            if self.target_xy is not None
            else np.tile([0.0, 28.0], (n, 1)),
            "expert": np.asarray(self.expert_xyz, float)
            if self.expert_xyz is not None
            else np.zeros((self.planned_frames, 3)),
        }


def _ns(seconds: float) -> int:
    return round(seconds * 1e9)


class MessageFactory:
    """Builds rosbags messages of the contract types."""

    def __init__(self):
        self.ts = contract_typestore()
        self.t = self.ts.types
        self._image_data = None

    def header(self, stamp_s: float, frame_id: str = "map"):
        ns = _ns(stamp_s)
        time = self.t["builtin_interfaces/msg/Time"](
            sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000
        )
        return self.t["std_msgs/msg/Header"](stamp=time, frame_id=frame_id)

    def pose(self, xyz, yaw: float = 0.0):
        p = self.t["geometry_msgs/msg/Point"](x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]))
        q = self.t["geometry_msgs/msg/Quaternion"](
            x=0.0, y=0.0, z=float(np.sin(yaw / 2)), w=float(np.cos(yaw / 2))
        )
        return self.t["geometry_msgs/msg/Pose"](position=p, orientation=q)

    def pose_stamped(self, stamp_s: float, xyz, yaw: float = 0.0):
        return self.t["geometry_msgs/msg/PoseStamped"](
            header=self.header(stamp_s), pose=self.pose(xyz, yaw)
        )

    def status(self, ep: SynthEpisode, stamp_s: float, frame: int, step: int, state: int):
        return self.t["cosfly_msgs/msg/EpisodeStatus"](
            header=self.header(stamp_s),
            episode_id=ep.episode_id,
            suite=ep.suite,
            map_family=ep.map_family,
            map_seed=ep.map_seed,
            difficulty=ep.difficulty,
            occ_rate=float(ep.occ_rate),
            planned_frames=ep.planned_frames,
            frame=frame,
            step=step,
            state=state,
        )

    def truth(
        self,
        stamp_s: float,
        frame: int,
        visible: bool,
        in_view: bool,
        vis_frac: float,
        distance: float,
        target_xy=(0.0, 28.0),
    ):
        bbox = np.array([480, 440, 520, 560], np.float32) if in_view else np.zeros(4, np.float32)
        return self.t["cosfly_msgs/msg/TargetTruth"](
            header=self.header(stamp_s),
            frame=frame,
            visible=bool(visible),
            in_view=bool(in_view),
            vis_frac=float(vis_frac),
            distance=float(distance),
            bbox=bbox,
            pose=self.pose((target_xy[0], target_xy[1], 0.9)),
        )

    def path(self, stamp_s: float, expert: np.ndarray, t0: float):
        poses = [self.pose_stamped(t0 + i * FRAME_DT, xyz) for i, xyz in enumerate(expert)]
        return self.t["nav_msgs/msg/Path"](header=self.header(stamp_s), poses=poses)

    def output(self, stamp_s: float, step: int, policy: str):
        return self.t["cosfly_msgs/msg/TrackerOutput"](
            header=self.header(stamp_s),
            step=step,
            bbox=np.array([480, 440, 520, 560], np.float32),
            visibility=0.9,
            horizon=8,
            action_chunk=np.zeros(32, np.float32),
            executed=np.zeros(4, np.float32),
            policy=policy,
            latency_ms=5.0,
        )

    def image(self, stamp_s: float):
        if self._image_data is None:
            rng = np.random.default_rng(0)  # noise: realistic payload size, no easy compression
            self._image_data = rng.integers(0, 256, IMAGE_HEIGHT * IMAGE_WIDTH * 3, dtype=np.uint8)
        return self.t["sensor_msgs/msg/Image"](
            header=self.header(stamp_s, "uav/camera_optical"),
            height=IMAGE_HEIGHT,
            width=IMAGE_WIDTH,
            encoding="rgb8",
            is_bigendian=0,
            step=IMAGE_WIDTH * 3,
            data=self._image_data,
        )


def episode_messages(
    ep: SynthEpisode, factory: MessageFactory | None = None, log_offset_s: float = 10.0
) -> list[tuple[int, str, Any]]:
    """(receive time ns, topic, message) of one episode; receive time = stamp + offset."""
    mk = factory or MessageFactory()
    a = ep.arrays()
    n = len(a["visible"])
    steps = ep.steps if ep.steps is not None else steps_touched(n)
    out: list[tuple[int, str, Any]] = []

    def put(stamp_s: float, topic: str, msg: Any, after: float = 0.0) -> None:
        out.append((_ns(stamp_s + log_offset_s + after), topic, msg))

    t0 = ep.t0
    put(t0, TOPIC_PATH, mk.path(t0, a["expert"], t0), after=-0.002)
    put(t0, TOPIC_STATUS, mk.status(ep, t0, 0, 0, RUNNING), after=-0.001)
    for f in range(n):
        stamp = t0 + f * FRAME_DT
        put(stamp, TOPIC_POSE, mk.pose_stamped(stamp, a["uav"][f]))
        put(
            stamp,
            TOPIC_TRUTH,
            mk.truth(
                stamp,
                f,
                a["visible"][f],
                a["in_view"][f],
                a["vis_frac"][f],
                a["distance"][f],
                a["target"][f],
            ),
        )
        if ep.images:
            put(stamp, TOPIC_IMAGE, mk.image(stamp))
        if f % FRAMES_PER_STEP == FRAMES_PER_STEP - 1:
            k = f // FRAMES_PER_STEP  # decision k is made on frames 5k..5k+4
            if 1 <= k <= steps:
                put(stamp, TOPIC_STATUS, mk.status(ep, stamp, f + 1, k, RUNNING), after=0.001)
            if k < ep.planned_frames // FRAMES_PER_STEP - 1 and k <= steps:
                put(stamp, TOPIC_OUTPUT, mk.output(stamp, k, ep.policy), after=0.002)
    if ep.state is not None:
        stamp = t0 + max(n - 1, 0) * FRAME_DT
        put(stamp, TOPIC_STATUS, mk.status(ep, stamp, n, steps, ep.state), after=0.003)
    return out


def write_bag(
    path: Path | str, messages: list[tuple[int, str, Any]], storage: str = "mcap"
) -> Path:
    """Write (receive ns, topic, message) tuples to a new rosbag2 folder, in receive order."""
    ts = contract_typestore()
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
    path = Path(path)
    with Writer(path, version=ROSBAG2_VERSION, storage_plugin=plugin) as writer:
        conns = {}
        for log_ns, topic, msg in sorted(messages, key=lambda m: m[0]):
            msgtype = msg.__msgtype__
            if topic not in conns:
                conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
            writer.write(conns[topic], log_ns, ts.serialize_cdr(msg, msgtype))
    return path


__all__ = [
    "COLLISION",
    "DONE",
    "MessageFactory",
    "SynthEpisode",
    "TYPES",
    "episode_messages",
    "write_bag",
]
