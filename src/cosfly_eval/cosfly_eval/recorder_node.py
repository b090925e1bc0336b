"""``ros2 run cosfly_eval recorder``: record the CosFly topics to crash-safe rosbag2 segments.

Parameters: ``output`` (folder, default runs/bags), ``storage`` (mcap | sqlite3),
``segment_seconds`` (60), ``flush_seconds`` (1.0), ``end_grace_seconds`` (0.5),
``start_lookback_seconds`` (0.5), ``reorder_seconds`` (0.2: messages are held this long
and recorded in their publishers' send order, so segmentation is right even when the
recorder falls behind), ``image_format`` (raw | jpeg; jpeg goes to
/cosfly/camera/image_raw/compressed), ``jpeg_quality`` (90), ``qos`` (adaptive | reliable |
best_effort), ``record_clock`` (false). Segmentation and crash safety: see recorder.py.
Bag timestamps are wall-clock receive times; timers run on the steady clock, so
``use_sim_time`` changes nothing here.

QoS. A reliable subscriber does not match a best-effort publisher, and a transient-local
subscriber does not match a volatile one, while the reverse pairs match. The sim bridge
publishes sensor topics best-effort (SensorDataQoS) when free-running and reliable in
lockstep, where a lost frame matters. So, like ``ros2 bag record``, the recorder adapts:
it starts each topic with the QoS the contract gives it (sensor topics reliable, so
lockstep frames are never lost and the first frames are not missed; prompt and expert path
reliable + transient-local), then every 0.5 s compares with the publishers it sees and
re-subscribes when they need something else (best-effort if any publisher is best-effort,
volatile if any is volatile). ``qos:=reliable`` / ``best_effort`` pin the reliability instead.
Subscriptions are raw (CDR bytes straight to the bag, no deserialisation).
"""

from __future__ import annotations

import importlib
import logging
import sys
import time

import rclpy
from cosfly_sim.ros_logging import route_to_ros
from cosfly_sim.ros_spin import spin_until_shutdown
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from cosfly_eval.bag_io import find_unclosed
from cosfly_eval.recorder import (
    CLOCK_TOPIC,
    DEFAULT_TOPICS,
    Recorder,
    RecorderConfig,
    ReorderBuffer,
    TopicSpec,
)

DEPTH = {"sensor": 50, "reliable": 100, "latched": 1}


def message_class(msgtype: str):
    """'pkg/msg/Name' -> the generated Python class."""
    package, kind, name = msgtype.split("/")
    return getattr(importlib.import_module(f"{package}.{kind}"), name)


class RecorderNode(Node):
    def __init__(self) -> None:
        super().__init__("cosfly_recorder")
        defaults = RecorderConfig()
        params = {
            name: self.declare_parameter(name, getattr(defaults, name)).value
            for name in (
                "output",
                "storage",
                "segment_seconds",
                "flush_seconds",
                "end_grace_seconds",
                "start_lookback_seconds",
                "image_format",
                "jpeg_quality",
            )
        }
        self.qos_mode = self.declare_parameter("qos", "adaptive").value
        if self.qos_mode not in ("adaptive", "reliable", "best_effort"):
            self.get_logger().error(
                f"qos must be adaptive, reliable or best_effort, got {self.qos_mode!r}; using adaptive"
            )
            self.qos_mode = "adaptive"
        record_clock = bool(self.declare_parameter("record_clock", False).value)
        for key in (
            "segment_seconds",
            "flush_seconds",
            "end_grace_seconds",
            "start_lookback_seconds",
        ):
            params[key] = float(params[key])
        config = RecorderConfig(**params)
        try:
            config.validate()
        except ValueError as err:
            self.get_logger().error(f"bad parameter: {err}; using the defaults for the bad ones")
            for key, value in params.items():
                try:
                    RecorderConfig(**{key: value}).validate()
                except ValueError:
                    setattr(config, key, getattr(defaults, key))
        route_to_ros(self, "cosfly_eval.recorder")
        self.topics: tuple[TopicSpec, ...] = DEFAULT_TOPICS + (
            (CLOCK_TOPIC,) if record_clock else ()
        )
        self.core = Recorder(config, topics=self.topics)
        unclosed = find_unclosed(config.output)
        if unclosed:
            self.get_logger().warning(
                f"{len(unclosed)} unclosed segment(s) under {config.output} from an earlier run"
                f" (e.g. {unclosed[0]}); restore them with: cosfly-bag recover {config.output}"
            )
        self.subs: dict[str, tuple[object, tuple]] = {}  # topic -> (subscription, qos key)
        self._warned: set[str] = set()
        reorder_s = float(self.declare_parameter("reorder_seconds", 0.2).value)
        if not 0.0 <= reorder_s <= 5.0:
            self.get_logger().error(
                f"reorder_seconds must be in [0, 5], got {reorder_s}; using 0.2"
            )
            reorder_s = 0.2
        self.reorder = ReorderBuffer(reorder_s)
        for spec in self.topics:
            self._subscribe(spec, self._initial_qos(spec))
        # Wall-clock timers: with use_sim_time a paused or absent /clock must not stop
        # flushing and segment rotation.
        wall = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(0.5, self._adapt_qos, clock=wall)
        self.create_timer(0.05, self._tick, clock=wall)
        self.get_logger().info(
            f"recording {len(self.topics)} topics to {config.output} ({config.storage}, images {config.image_format}, "
            f"segments of {config.segment_seconds:g} s, flush every {config.flush_seconds:g} s, qos {self.qos_mode})"
        )

    # -------------------------------------------------------------- QoS

    def _initial_qos(self, spec: TopicSpec) -> tuple:
        reliable = self.qos_mode != "best_effort"
        return (reliable, spec.kind == "latched")

    def _profile(self, spec: TopicSpec, key: tuple) -> QoSProfile:
        reliable, transient = key
        return QoSProfile(
            history=HistoryPolicy.KEEP_LAST,
            depth=DEPTH[spec.kind],
            reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
            durability=DurabilityPolicy.TRANSIENT_LOCAL if transient else DurabilityPolicy.VOLATILE,
        )

    def _subscribe(self, spec: TopicSpec, key: tuple) -> None:
        old = self.subs.pop(spec.topic, None)
        if old is not None:
            self.destroy_subscription(old[0])
        sub = self.create_subscription(
            message_class(spec.msgtype),
            spec.topic,
            lambda data, info, topic=spec.topic: self._on_message(topic, data, info),
            self._profile(spec, key),
            raw=True,
        )
        self.subs[spec.topic] = (sub, key)

    def _adapt_qos(self) -> None:
        for spec in self.topics:
            pubs = self.get_publishers_info_by_topic(spec.topic)
            if not pubs:
                continue
            wrong = {p.topic_type for p in pubs} - {spec.msgtype}
            if wrong and spec.topic not in self._warned:
                self._warned.add(spec.topic)
                self.get_logger().warning(
                    f"{spec.topic}: publishers of {sorted(wrong)}, recording only {spec.msgtype}"
                )
            pubs = [p for p in pubs if p.topic_type == spec.msgtype]
            if not pubs:
                continue
            current = self.subs[spec.topic][1]
            all_reliable = all(
                p.qos_profile.reliability == ReliabilityPolicy.RELIABLE for p in pubs
            )
            all_transient = all(
                p.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in pubs
            )
            reliable = {"adaptive": all_reliable, "reliable": True, "best_effort": False}[
                self.qos_mode
            ]
            wanted = (reliable, all_transient)
            if wanted != current:
                self.get_logger().info(
                    f"{spec.topic}: publishers offer {'reliable' if all_reliable else 'best-effort'}"
                    f"{', transient-local' if all_transient else ''}; re-subscribing to match"
                )
                self._subscribe(spec, wanted)

    # -------------------------------------------------------------- data

    def _on_message(self, topic: str, data: bytes, info: dict) -> None:
        # Bag time = receive time (as ros2 bag record); order = the publisher's send time.
        received = info.get("received_timestamp") or time.time_ns()
        self.reorder.push(info.get("source_timestamp") or received, (topic, data, received))
        self._record(self.reorder.pop_ready())

    def _record(self, items: list[tuple]) -> None:
        for topic, data, received in items:
            try:
                self.core.handle(topic, data, received)
            except Exception as err:  # a write error must not kill the recorder
                self.get_logger().error(f"cannot record a message on {topic}: {err}")

    def _tick(self) -> None:
        self._record(self.reorder.pop_ready())
        try:
            self.core.tick()
        except Exception as err:
            self.get_logger().error(f"segment rotation failed: {err}")

    def shutdown(self) -> None:
        # After Ctrl-C the ROS context is gone, so the last lines go to stderr directly.
        core_log = logging.getLogger("cosfly_eval.recorder")
        core_log.handlers.clear()
        stream = logging.StreamHandler(sys.stderr)
        stream.setFormatter(logging.Formatter("[recorder] %(message)s"))
        core_log.addHandler(stream)
        self._record(self.reorder.drain())
        self.core.close()
        counts = ", ".join(f"{t} {n}" for t, n in sorted(self.core.written.items()))
        core_log.info("wrote %d messages (%s)", sum(self.core.written.values()), counts or "none")


def main(args: list[str] | None = None) -> int:
    argv = sys.argv if args is None else args
    if any(a in ("-h", "--help") for a in argv[1:]) and "--ros-args" not in argv:
        print(__doc__)
        print(
            "Example: ros2 run cosfly_eval recorder --ros-args -p output:=runs/bags -p storage:=mcap"
        )
        return 0
    rclpy.init(args=args)
    node = RecorderNode()
    try:
        spin_until_shutdown(node)
    finally:
        node.shutdown()
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
