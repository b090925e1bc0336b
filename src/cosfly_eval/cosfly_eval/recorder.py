"""Crash-safe segmented recorder core (pure Python; the ROS shell is ``recorder_node.py``).

Messages arrive as raw CDR bytes (``Recorder.handle``) and go to rosbag2 segments:

    <output>/<episode_id>/seg-0000/      one standard rosbag2 folder each (mcap or sqlite3)
    <output>/run/seg-0000/               messages outside any episode (before the first one,
                                         between an episode's end and the next start)
    <output>/segments.jsonl              one JSON line per closed segment (path, episode,
                                         storage, message counts, first/last bag time)

A segment is closed (summary, metadata.yaml: any rosbag2 reader opens it) when an
EpisodeStatus names a new episode, ``end_grace_seconds`` after an EpisodeStatus with state
DONE / COLLISION / ABORTED (the grace keeps the final frame's messages, which travel on other
topics and may arrive just after the end status, with their episode), every
``segment_seconds``, and at shutdown. Symmetrically, a message received while no episode
runs is held for ``start_lookback_seconds`` before it goes to ``run/``: if an EpisodeStatus
of a new episode arrives meanwhile, the held messages (its expert path, prompt, first frame,
received before its first status) go to that episode's segment instead. Every ``flush_seconds`` the open segment is flushed
(``BagWriter.flush``), so a kill -9 loses at most that much (plus, between episodes, the
held messages below): ``cosfly-bag recover`` rebuilds the open segment from the disk.

Latched topics (the prompt and the expert path) are written again, with their original bag
timestamp, at the start of each segment, so every segment is self-contained; the readers in
``bag_io`` yield such exact repeats once when they read several segments together.

Bag timestamps are the wall-clock receive time (ns since the epoch), like ``ros2 bag
record`` without sim time; the evaluator pairs messages by their header stamps.
Camera images are written raw (``image_format='raw'``) or as JPEG ``sensor_msgs/
CompressedImage`` on ``<image topic>/compressed`` (``'jpeg'``, format string ``jpeg``);
an image that cannot be encoded is written raw rather than dropped.
"""

from __future__ import annotations

import heapq
import json
import logging
import re
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cosfly_eval.bag_io import STORAGES, BagWriter, contract_typestore
from cosfly_sim import topics

log = logging.getLogger("cosfly_eval.recorder")

IMAGE_TOPIC = topics.TOPIC_IMAGE
JPEG_TOPIC = IMAGE_TOPIC + "/compressed"
STATUS_TOPIC = topics.TOPIC_STATUS
END_STATES = {1, 2, 3}  # EpisodeStatus DONE, COLLISION, ABORTED


@dataclass(frozen=True)
class TopicSpec:
    topic: str
    msgtype: str
    kind: str  # 'sensor' (best-effort in free mode, reliable in lockstep), 'reliable', 'latched'


DEFAULT_TOPICS: tuple[TopicSpec, ...] = (
    TopicSpec(IMAGE_TOPIC, "sensor_msgs/msg/Image", "sensor"),
    TopicSpec(topics.TOPIC_CAMERA_INFO, "sensor_msgs/msg/CameraInfo", "sensor"),
    TopicSpec(topics.TOPIC_POSE, "geometry_msgs/msg/PoseStamped", "sensor"),
    TopicSpec(topics.TOPIC_TRUTH, "cosfly_msgs/msg/TargetTruth", "sensor"),
    TopicSpec(topics.TOPIC_PROMPT, "std_msgs/msg/String", "latched"),
    TopicSpec(topics.TOPIC_OUTPUT, "cosfly_msgs/msg/TrackerOutput", "reliable"),
    TopicSpec(topics.TOPIC_CMD, "cosfly_msgs/msg/WaypointDelta", "reliable"),
    TopicSpec(STATUS_TOPIC, "cosfly_msgs/msg/EpisodeStatus", "reliable"),
    TopicSpec(topics.TOPIC_PATH, "nav_msgs/msg/Path", "latched"),
    TopicSpec(topics.TOPIC_VIZ, "visualization_msgs/msg/ImageMarker", "reliable"),
)
# Not /cosfly/sim/expert_chunk: the bridge computes the expert's chunk only while someone
# subscribes to it, so recording it by default would change the run it records.
CLOCK_TOPIC = TopicSpec(topics.TOPIC_CLOCK, "rosgraph_msgs/msg/Clock", "reliable")


@dataclass
class RecorderConfig:
    output: str = "runs/bags"  # folder; created if missing
    storage: str = "mcap"  # mcap | sqlite3
    segment_seconds: float = 60.0  # wall seconds per segment at most
    flush_seconds: float = 1.0  # a kill -9 loses at most this much (see module docstring)
    end_grace_seconds: float = 0.5
    start_lookback_seconds: float = 0.5
    image_format: str = "raw"  # raw | jpeg
    jpeg_quality: int = 90

    def validate(self) -> None:
        if self.storage not in STORAGES:
            raise ValueError(f"storage must be one of {sorted(STORAGES)}, got {self.storage!r}")
        if self.image_format not in ("raw", "jpeg"):
            raise ValueError(f"image_format must be raw or jpeg, got {self.image_format!r}")
        for name in ("end_grace_seconds", "start_lookback_seconds"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0 <= value < 60):
                raise ValueError(f"{name} must be in [0, 60) s, got {value!r}")
        for name in ("segment_seconds", "flush_seconds"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and value > 0 and np.isfinite(value)):
                raise ValueError(f"{name} must be a positive number, got {value!r}")
        if not 1 <= int(self.jpeg_quality) <= 100:
            raise ValueError(f"jpeg_quality must be 1..100, got {self.jpeg_quality!r}")


class ReorderBuffer:
    """Puts messages of different topics back in publication order before they are recorded.

    An executor serves ready subscriptions in a fixed order, so when the recorder falls
    behind, an episode's first status can be handled before the last frames of the episode
    before (or after the first frames of its own), and segmentation would put them in the
    wrong episode. Each message is held ``delay`` seconds after it was received and released
    in order of its publisher's source timestamp.
    """

    def __init__(self, delay: float, clock: Callable[[], float] = time.monotonic):
        self.delay = delay
        self.clock = clock
        self._heap: list[tuple[int, int, float, tuple]] = []
        self._seq = 0

    def push(self, order_ns: int, item: tuple) -> None:
        self._seq += 1
        heapq.heappush(self._heap, (int(order_ns), self._seq, self.clock(), item))

    def pop_ready(self) -> list[tuple]:
        """Items whose turn has come (the oldest by source time, once held ``delay`` s)."""
        now = self.clock()
        out = []
        while self._heap and now - self._heap[0][2] >= self.delay:
            out.append(heapq.heappop(self._heap)[3])
        return out

    def drain(self) -> list[tuple]:
        out = [entry[3] for entry in sorted(self._heap)]
        self._heap.clear()
        return out

    def __len__(self) -> int:
        return len(self._heap)


def _folder_name(episode_id: str | None) -> str:
    if not episode_id:
        return "run"
    return re.sub(r"[^A-Za-z0-9._-]", "_", episode_id).lstrip(".") or "run"


@dataclass
class _Segment:
    path: Path
    episode_id: str | None
    writer: BagWriter
    opened: float  # monotonic
    counts: Counter = field(default_factory=Counter)
    first_ns: int | None = None
    last_ns: int | None = None
    written_latched: dict[str, bytes] = field(default_factory=dict)


class Recorder:
    """Writes raw messages to segments. ``handle`` per message, ``tick`` now and then (both
    apply the time-based rules), ``close`` at the end. Not thread-safe: call from one thread.

    clock: monotonic seconds, for segment/flush/grace timing (injectable for tests).
    """

    def __init__(
        self,
        config: RecorderConfig,
        topics=DEFAULT_TOPICS,
        clock: Callable[[], float] = time.monotonic,
    ):
        config.validate()
        self.config = config
        self.output = Path(config.output)
        self.output.mkdir(parents=True, exist_ok=True)
        self.types = {t.topic: t.msgtype for t in topics}
        self.latched = {t.topic for t in topics if t.kind == "latched"}
        self.clock = clock
        self.typestore = contract_typestore()
        self.segment: _Segment | None = None
        self.episode_id: str | None = None
        self.ended_at: float | None = None
        self.last_flush = clock()
        self.latched_cache: dict[str, tuple[str, int, bytes]] = {}  # topic -> (type, ns, data)
        # Messages received while no episode runs: (received, topic, type, bag ns, data).
        self.held: list[tuple[float, str, str, int, bytes]] = []
        self.closed_segments: list[Path] = []
        self.received: Counter = Counter()
        self.written: Counter = Counter()
        self.jpeg_failures = 0

    # ------------------------------------------------------------------ messages

    def handle(
        self,
        topic: str,
        rawdata: bytes,
        timestamp_ns: int | None = None,
        msgtype: str | None = None,
    ) -> None:
        """Record one CDR message received on ``topic`` (type from the topic table unless
        given); ``timestamp_ns`` defaults to the wall-clock now."""
        now = self.clock()
        timestamp_ns = time.time_ns() if timestamp_ns is None else int(timestamp_ns)
        msgtype = msgtype or self.types[topic]
        rawdata = bytes(rawdata)
        self.received[topic] += 1
        end_after = False
        if topic == STATUS_TOPIC:
            end_after = self._on_status(rawdata, now)
        self._apply_time_rules(now)
        if topic == IMAGE_TOPIC and self.config.image_format == "jpeg":
            topic, msgtype, rawdata = self._to_jpeg(rawdata)
        if topic in self.latched:
            self.latched_cache[topic] = (msgtype, timestamp_ns, rawdata)
        if self.episode_id is None and self.config.start_lookback_seconds > 0:
            self.held.append((now, topic, msgtype, timestamp_ns, rawdata))
        else:
            self._write(topic, msgtype, timestamp_ns, rawdata, now)
        if end_after:
            self.ended_at = now

    def _on_status(self, rawdata: bytes, now: float) -> bool:
        """Start a new episode's segment if the status names a new episode; True if it ends one."""
        try:
            status = self.typestore.deserialize_cdr(rawdata, "cosfly_msgs/msg/EpisodeStatus")
        except Exception as err:  # malformed status: record it, keep the segmentation
            log.warning("undecodable EpisodeStatus (%s); recorded as is", err)
            return False
        episode_id = status.episode_id or None
        if episode_id != self.episode_id or (
            self.ended_at is not None and status.state not in END_STATES
        ):
            self._release_held(now, older_than=self.config.start_lookback_seconds)
            self._close_segment("new episode")
            self.episode_id = episode_id
            self.ended_at = None
            self._release_held(now)  # the rest belongs to the new episode
        return int(status.state) in END_STATES and self.ended_at is None

    def _to_jpeg(self, rawdata: bytes) -> tuple[str, str, bytes]:
        import cv2

        try:
            img = self.typestore.deserialize_cdr(rawdata, "sensor_msgs/msg/Image")
            channels = {"rgb8": 3, "bgr8": 3, "mono8": 1, "rgba8": 4, "bgra8": 4}[img.encoding]
            pixels = np.asarray(img.data, dtype=np.uint8)
            rows = pixels[: img.height * img.step].reshape(img.height, img.step)
            pixels = rows[:, : img.width * channels].reshape(img.height, img.width, channels)
            convert = {
                "rgb8": cv2.COLOR_RGB2BGR,
                "rgba8": cv2.COLOR_RGBA2BGR,
                "bgra8": cv2.COLOR_BGRA2BGR,
            }
            if img.encoding in convert:
                pixels = cv2.cvtColor(pixels, convert[img.encoding])
            ok, jpeg = cv2.imencode(
                ".jpg", pixels, [cv2.IMWRITE_JPEG_QUALITY, int(self.config.jpeg_quality)]
            )
            if not ok:
                raise ValueError("cv2.imencode failed")
        except Exception as err:  # keep the frame: write it raw
            self.jpeg_failures += 1
            if self.jpeg_failures in (1, 10, 100):
                log.warning(
                    "cannot JPEG-encode an image (%s); recorded raw (%d so far)",
                    err,
                    self.jpeg_failures,
                )
            return IMAGE_TOPIC, "sensor_msgs/msg/Image", rawdata
        compressed = self.typestore.types["sensor_msgs/msg/CompressedImage"](
            header=img.header, format="jpeg", data=np.frombuffer(jpeg.tobytes(), dtype=np.uint8)
        )
        data = self.typestore.serialize_cdr(compressed, "sensor_msgs/msg/CompressedImage")
        return JPEG_TOPIC, "sensor_msgs/msg/CompressedImage", bytes(data)

    def _write(
        self, topic: str, msgtype: str, timestamp_ns: int, rawdata: bytes, now: float
    ) -> None:
        seg = self.segment or self._open_segment(now)
        if topic in self.latched and seg.written_latched.get(topic) == rawdata:
            return  # a transient-local replay after a resubscription: already in this segment
        seg.writer.write(topic, msgtype, timestamp_ns, rawdata)
        seg.counts[topic] += 1
        seg.first_ns = timestamp_ns if seg.first_ns is None else min(seg.first_ns, timestamp_ns)
        seg.last_ns = timestamp_ns if seg.last_ns is None else max(seg.last_ns, timestamp_ns)
        if topic in self.latched:
            seg.written_latched[topic] = rawdata
        self.written[topic] += 1

    # ------------------------------------------------------------------ segments

    def tick(self) -> None:
        """Apply the time-based rules (end grace, segment length, flush); call ~5x a second."""
        self._apply_time_rules(self.clock())

    def _release_held(self, now: float, older_than: float = -1.0) -> None:
        """Write the held messages received more than ``older_than`` s ago (all by default)
        to the current segment."""
        keep = []
        for item in self.held:
            if now - item[0] > older_than:
                self._write(*item[1:], now)
            else:
                keep.append(item)
        self.held = keep

    def _apply_time_rules(self, now: float) -> None:
        if self.held and self.episode_id is None:
            self._release_held(now, older_than=self.config.start_lookback_seconds)
        if self.ended_at is not None and now - self.ended_at >= self.config.end_grace_seconds:
            self._close_segment("episode ended")
            self.episode_id = None
            self.ended_at = None
        seg = self.segment
        if seg is not None and now - seg.opened >= self.config.segment_seconds:
            self._close_segment("segment_seconds")
        if self.segment is not None and now - self.last_flush >= self.config.flush_seconds:
            self.segment.writer.flush()
            self.last_flush = now

    def _next_segment_path(self, folder: Path) -> Path:
        taken = [
            int(m.group(1)) for p in folder.glob("seg-*") if (m := re.match(r"seg-(\d+)", p.name))
        ]
        return folder / f"seg-{max(taken, default=-1) + 1:04d}"

    def _open_segment(self, now: float) -> _Segment:
        folder = self.output / _folder_name(self.episode_id)
        folder.mkdir(parents=True, exist_ok=True)
        path = self._next_segment_path(folder)
        self.segment = _Segment(
            path, self.episode_id, BagWriter(path, storage=self.config.storage), now
        )
        self.last_flush = now
        log.info("recording to %s", path)
        for topic, (msgtype, ts, data) in self.latched_cache.items():
            self._write(topic, msgtype, ts, data, now)
        return self.segment

    def _close_segment(self, why: str) -> None:
        seg, self.segment = self.segment, None
        if seg is None:
            return
        seg.writer.close()
        self.closed_segments.append(seg.path)
        entry = {
            "path": str(seg.path.relative_to(self.output)),
            "episode_id": seg.episode_id or "",
            "storage": self.config.storage,
            "messages": sum(seg.counts.values()),
            "topics": dict(seg.counts),
            "first_ns": seg.first_ns,
            "last_ns": seg.last_ns,
            "closed_because": why,
        }
        with open(self.output / "segments.jsonl", "a") as f:
            f.write(json.dumps(entry) + "\n")
        log.info("closed %s (%d messages, %s)", seg.path, entry["messages"], why)

    def close(self) -> None:
        """Write what is held and close the open segment (normal shutdown)."""
        self._release_held(self.clock())
        self._close_segment("shutdown")
