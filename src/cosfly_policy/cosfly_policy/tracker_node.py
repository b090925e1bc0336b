"""``ros2 run cosfly_policy tracker``: the tracker node, a thin shell over TrackerCore.

It converts messages to plain values for the core (tracker_core.py, which holds all the
logic and is tested without ROS) and publishes the decisions it returns. Run with
``--help`` for parameters and topics.
"""

from __future__ import annotations

import logging
import sys

from cosfly_sim.topics import (
    TOPIC_CAMERA_INFO,
    TOPIC_CMD,
    TOPIC_EXPERT_CHUNK,
    TOPIC_IMAGE,
    TOPIC_OUTPUT,
    TOPIC_POSE,
    TOPIC_PROMPT,
    TOPIC_STATUS,
    TOPIC_TRUTH,
    TOPIC_VIZ,
)

USAGE = """\
usage: ros2 run cosfly_policy tracker [--help] [--ros-args -p NAME:=VALUE ...]

CosFly tracker: keeps the window of the last 5 camera frames, UAV poses and target history,
runs a policy once per decision step (5 frames = 2.5 s of sim time) and publishes its
output and the executed waypoint delta. Any decision it cannot make safely (bad or missing
input, empty prompt, unusable checkpoint, policy error, non-finite output) is published as
a HOLD: zero delta, visibility 0, and a log line that says why. The node never exits on
bad input.

parameters:
  policy          cosfly-vla | openvla-style | servo | expert         (default cosfly-vla)
  checkpoint      checkpoint path; "" = the policy's shipped default;
                  "random" = an untrained model (tests)              (default "")
  history_source  truth: previous boxes/visibility from TargetTruth (the paper's protocol)
                  predicted: the tracker's own last prediction fed back (default truth)
  device          torch device for learned policies                   (default cpu)
  seed            seed of a learned policy's flow noise (and of an untrained init)
                                                                      (default 0)
  threads         torch threads for learned policies; 0 = torch's default. With the
                  simulator on the same 2 cores, 1 avoids thread-pool stalls (default 0)
  sensor_reliability  best_effort (matches reliable and best-effort publishers) | reliable
                                                                      (default best_effort)
  grace_s         wall seconds to wait for a step's remaining inputs after its newest
                  frame arrived, before holding                       (default 0.5)
  input_timeout_s wall seconds without new input for an incomplete step (default 3.0)
  use_sim_time    true unless given explicitly

subscribes:
  /cosfly/camera/image_raw    sensor_msgs/Image (rgb8 640x360)
  /cosfly/camera/camera_info  sensor_msgs/CameraInfo
  /cosfly/uav/pose            geometry_msgs/PoseStamped (map)
  /cosfly/target/truth        cosfly_msgs/TargetTruth
  /cosfly/task/prompt         std_msgs/String (transient local or volatile)
  /cosfly/episode/status      cosfly_msgs/EpisodeStatus
  /cosfly/sim/expert_chunk    privileged expert chunk (policy:=expert only)
publishes:
  /cosfly/tracker/output      cosfly_msgs/TrackerOutput (reliable, depth 10)
  /cosfly/cmd/waypoint        cosfly_msgs/WaypointDelta (reliable, depth 10; stamp = decision time)
  /cosfly/viz/boxes           visualization_msgs/ImageMarker (predicted box green, truth box red,
                              pixels on 640x360)

example:
  ros2 run cosfly_policy tracker --ros-args -p policy:=servo -p history_source:=predicted
"""

POLICIES = ("cosfly-vla", "openvla-style", "servo", "pursuit", "expert")


LEARNED = ("cosfly-vla", "openvla-style")


def load_policy(name: str, checkpoint: str, device: str, seed: int = 0):
    """(policy, "") or (None, a readable reason). Never raises."""
    if name not in POLICIES:
        return None, f"unknown policy {name!r}; expected one of {', '.join(POLICIES)}"
    try:
        from cosfly_policy.policies import make_policy

        if name == "expert":
            return make_policy(name), ""
        if name in LEARNED:
            return make_policy(name, checkpoint=checkpoint or None, device=device, seed=seed), ""
        return make_policy(name, checkpoint=checkpoint or None, device=device), ""
    except Exception as exc:  # missing, truncated or mismatched checkpoints all land here
        where = f" from checkpoint {checkpoint!r}" if checkpoint else ""
        return None, f"cannot load policy {name!r}{where}: {type(exc).__name__}: {exc}"


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    user_args = argv[: argv.index("--ros-args")] if "--ros-args" in argv else argv
    if "-h" in user_args or "--help" in user_args:
        print(USAGE, end="")
        return 0
    import signal

    if _IMPORT_ERROR is not None:  # say what is missing instead of failing obscurely later
        raise _IMPORT_ERROR
    import rclpy
    from cosfly_sim.ros_spin import spin_until_shutdown
    from rclpy.signals import SignalHandlerOptions

    def interrupt(signum, frame):
        raise KeyboardInterrupt

    # Our own handlers, so the context is still valid when the summary is logged.
    rclpy.init(args=["tracker", *argv], signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGINT, interrupt)
    signal.signal(signal.SIGTERM, interrupt)
    node = None
    try:
        node = TrackerNode(sim_time_given=any("use_sim_time" in a for a in argv))
        spin_until_shutdown(node)
    finally:
        if node is not None:
            if not node.core.ended:
                node.core.log_episode_summary("tracker shutting down")
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


# ROS imports are deferred so that `--help` works without a ROS environment.
try:
    import numpy as np
    from builtin_interfaces.msg import Time
    from cosfly_sim.conventions import ns_to_stamp, stamp_to_ns
    from cosfly_sim.limits import IMAGE_HEIGHT, IMAGE_WIDTH
    from geometry_msgs.msg import Point, PoseStamped
    from rclpy.clock import Clock, ClockType
    from rclpy.node import Node
    from rclpy.parameter import Parameter
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image
    from std_msgs.msg import ColorRGBA, Header, String
    from visualization_msgs.msg import ImageMarker

    from cosfly_msgs.msg import EpisodeStatus, TargetTruth, TrackerOutput, WaypointDelta
    from cosfly_policy.tracker_core import (
        HISTORY_SOURCES,
        Decision,
        TrackerConfig,
        TrackerCore,
        grid_box_to_pixels,
    )

    _IMPORT_ERROR: ImportError | None = None
except ImportError as exc:  # pragma: no cover - only without a ROS environment
    Node = object
    _IMPORT_ERROR = exc

PREDICTED_COLOR = (0.1, 0.9, 0.2, 1.0)
TRUTH_COLOR = (0.95, 0.1, 0.1, 1.0)
CAMERA_FRAME = "uav/camera_optical"


def _time(ns: int) -> Time:
    sec, nanosec = ns_to_stamp(ns)
    return Time(sec=sec, nanosec=nanosec)


class _ToRosLog(logging.Handler):
    """Forward the policies' python logging (cosfly_policy.*) to the node's ROS logger."""

    def __init__(self, node: Node):
        super().__init__()
        self.node = node

    def emit(self, record: logging.LogRecord) -> None:
        if record.levelno >= logging.ERROR:
            level = "error"
        elif record.levelno >= logging.WARNING:
            level = "warn"
        else:
            level = "info"
        self.node._log(level, f"{record.name}: {self.format(record)}")


class TrackerNode(Node):
    def __init__(self, sim_time_given: bool = False):
        overrides = [] if sim_time_given else [Parameter("use_sim_time", Parameter.Type.BOOL, True)]
        super().__init__("cosfly_tracker", parameter_overrides=overrides)
        p = {
            "policy": self.declare_parameter("policy", "cosfly-vla").value,
            "checkpoint": self.declare_parameter("checkpoint", "").value,
            "history_source": self.declare_parameter("history_source", "truth").value,
            "device": self.declare_parameter("device", "cpu").value,
            "seed": self.declare_parameter("seed", 0).value,
            "threads": self.declare_parameter("threads", 0).value,
            "sensor_reliability": self.declare_parameter("sensor_reliability", "best_effort").value,
            "grace_s": self.declare_parameter("grace_s", 0.5).value,
            "input_timeout_s": self.declare_parameter("input_timeout_s", 3.0).value,
        }
        log = self.get_logger()
        for name in ("cosfly_policy", "cosfly_sim"):
            py_log = logging.getLogger(name)
            py_log.handlers[:] = [_ToRosLog(self)]
            py_log.setLevel(logging.INFO)
            py_log.propagate = False
        if p["history_source"] not in HISTORY_SOURCES:
            log.error(
                f"history_source {p['history_source']!r} is not one of {HISTORY_SOURCES}; "
                "using 'truth'"
            )
            p["history_source"] = "truth"
        self.policy_id = str(p["policy"])
        if self.policy_id in LEARNED and int(p["threads"]) > 0:
            import torch

            torch.set_num_threads(int(p["threads"]))
        policy, error = load_policy(
            self.policy_id, str(p["checkpoint"]), str(p["device"]), seed=int(p["seed"])
        )
        if error:
            log.error(f"{error}. Every decision will be a HOLD (zero delta, visibility 0).")
        else:
            log.info(
                f"policy {self.policy_id} loaded"
                + (f" from {p['checkpoint']}" if p["checkpoint"] else "")
                + f" on {p['device']}; history_source={p['history_source']}"
            )
        self.core = TrackerCore(
            policy,
            self.policy_id,
            TrackerConfig(
                history_source=p["history_source"],
                grace_s=float(p["grace_s"]),
                input_timeout_s=float(p["input_timeout_s"]),
            ),
            log=self._log,
            policy_error=error,
            needs_privileged=self.policy_id == "expert",
        )
        self._camera_frame = CAMERA_FRAME
        self._camera_info_warned = False

        reliable = QoSProfile(
            depth=10, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST
        )
        if p["sensor_reliability"] not in ("best_effort", "reliable"):
            log.error(f"sensor_reliability {p['sensor_reliability']!r} unknown; using best_effort")
            p["sensor_reliability"] = "best_effort"
        sensor = QoSProfile(
            depth=10,
            reliability=ReliabilityPolicy.BEST_EFFORT
            if p["sensor_reliability"] == "best_effort"
            else ReliabilityPolicy.RELIABLE,
            history=HistoryPolicy.KEEP_LAST,
        )
        latched = QoSProfile(
            depth=1,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL,
        )
        volatile_any = QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)

        self.pub_output = self.create_publisher(TrackerOutput, TOPIC_OUTPUT, reliable)
        self.pub_waypoint = self.create_publisher(WaypointDelta, TOPIC_CMD, reliable)
        self.pub_viz = self.create_publisher(ImageMarker, TOPIC_VIZ, reliable)

        # The status subscription comes first: when a new episode's status and its first
        # frames are ready in the same spin, the executor serves it first.
        self.create_subscription(
            EpisodeStatus, TOPIC_STATUS, self._guarded(self._on_status), reliable
        )
        self.create_subscription(String, TOPIC_PROMPT, self._guarded(self._on_prompt), latched)
        self.create_subscription(String, TOPIC_PROMPT, self._guarded(self._on_prompt), volatile_any)
        self.create_subscription(
            CameraInfo, TOPIC_CAMERA_INFO, self._guarded(self._on_camera_info), sensor
        )
        self.create_subscription(TargetTruth, TOPIC_TRUTH, self._guarded(self._on_truth), sensor)
        self.create_subscription(Image, TOPIC_IMAGE, self._guarded(self._on_image), sensor)
        self.create_subscription(PoseStamped, TOPIC_POSE, self._guarded(self._on_pose), sensor)
        if self.policy_id == "expert":
            self._subscribe_expert()
        # Deadlines are wall time: sim time may stand still (lockstep) or restart at 0.
        self.create_timer(
            0.05, self._guarded(self._poll), clock=Clock(clock_type=ClockType.STEADY_TIME)
        )
        log.info(
            f"tracker ready: policy={self.policy_id} history_source={p['history_source']} "
            f"sensors={p['sensor_reliability']}"
        )

    def _guarded(self, callback):
        """Wrap a callback so an exception is logged as an error instead of ending spin()."""

        def run(*args) -> None:
            try:
                callback(*args)
            except Exception as exc:
                self.get_logger().error(
                    f"{callback.__name__}: {type(exc).__name__}: {exc}; input dropped"
                )

        return run

    def _log(self, level: str, msg: str) -> None:
        # One call site per severity: rclpy refuses a call site that changes severity.
        if level == "error":
            self.get_logger().error(msg)
        elif level == "warn":
            self.get_logger().warning(msg)
        else:
            self.get_logger().info(msg)

    # ---- inputs (every callback is guarded: a bug or odd message must not kill the node) --

    def _on_status(self, msg: EpisodeStatus) -> None:
        self._publish(
            self.core.on_episode(
                msg.episode_id,
                int(msg.state),
                step=int(msg.step),
                frame=int(msg.frame),
                suite=msg.suite,
                map_family=msg.map_family,
                planned_frames=int(msg.planned_frames),
            )
        )

    def _on_prompt(self, msg: String) -> None:
        self.core.on_prompt(msg.data)

    def _on_camera_info(self, msg: CameraInfo) -> None:
        if (msg.width, msg.height) != (IMAGE_WIDTH, IMAGE_HEIGHT) and not self._camera_info_warned:
            self._camera_info_warned = True
            self.get_logger().warning(
                f"camera_info says {msg.width}x{msg.height}; the policy expects "
                f"{IMAGE_WIDTH}x{IMAGE_HEIGHT} frames (others are rejected)"
            )

    def _on_image(self, msg: Image) -> None:
        self._camera_frame = msg.header.frame_id or CAMERA_FRAME
        stamp = stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec)
        self._publish(
            self.core.on_image(stamp, msg.width, msg.height, msg.encoding, msg.step, msg.data)
        )

    def _on_pose(self, msg: PoseStamped) -> None:
        if msg.header.frame_id not in ("map", ""):
            self.get_logger().warning(
                f"pose in frame {msg.header.frame_id!r}, expected 'map'", throttle_duration_sec=10.0
            )
        pos, q = msg.pose.position, msg.pose.orientation
        stamp = stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec)
        self._publish(self.core.on_pose(stamp, (pos.x, pos.y, pos.z), (q.x, q.y, q.z, q.w)))

    def _on_truth(self, msg: TargetTruth) -> None:
        stamp = stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec)
        bbox = np.asarray(msg.bbox, np.float64)
        if np.all(np.isfinite(bbox)) and msg.in_view:
            self.pub_viz.publish(self._marker(stamp, bbox, "truth", 1, TRUTH_COLOR))
        self._publish(self.core.on_truth(int(msg.frame), stamp, bbox, bool(msg.visible)))

    def _subscribe_expert(self) -> None:
        """policy:=expert answers from the bridge's privileged expert chunk (TrackerOutput,
        transient local, stamped with the decision time; see cosfly_sim.expert_policy)."""
        from cosfly_sim.ros_convert import privileged_from_expert_chunk

        def on_chunk(msg: TrackerOutput) -> None:
            stamp = stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec)
            try:
                privileged = privileged_from_expert_chunk(msg)
            except Exception as exc:
                self.get_logger().error(f"unusable expert chunk at t={stamp / 1e9:.3f}s: {exc}")
                return
            self._publish(self.core.on_privileged(stamp, privileged))

        latched = QoSProfile(
            depth=1,
            reliability=ReliabilityPolicy.RELIABLE,
            durability=DurabilityPolicy.TRANSIENT_LOCAL,
        )
        self.create_subscription(
            TrackerOutput, TOPIC_EXPERT_CHUNK, self._guarded(on_chunk), latched
        )

    def _poll(self) -> None:
        self._publish(self.core.poll())

    # ---- outputs -------------------------------------------------------------------

    def _publish(self, decisions: list[Decision]) -> None:
        for d in decisions:
            stamp = _time(d.stamp_ns)
            out = TrackerOutput(header=Header(stamp=stamp, frame_id=d.frame_id))
            out.step = int(d.step)
            out.bbox = [float(v) for v in d.bbox]
            out.visibility = float(d.visibility)
            out.horizon = int(d.horizon)
            out.action_chunk = [float(v) for v in d.action_chunk]
            out.executed = [float(v) for v in d.executed]
            out.policy = d.policy
            out.latency_ms = float(d.latency_ms)
            dx, dy, dz, dyaw = (float(v) for v in d.executed)
            cmd = WaypointDelta(
                header=Header(stamp=stamp, frame_id=d.frame_id), dx=dx, dy=dy, dz=dz, dyaw=dyaw
            )
            # The command first: a lockstep simulator is waiting for it.
            self.pub_waypoint.publish(cmd)
            self.pub_output.publish(out)
            if not d.hold:
                self.pub_viz.publish(
                    self._marker(d.stamp_ns, d.bbox, "predicted", 0, PREDICTED_COLOR)
                )

    def _marker(self, stamp_ns: int, box, ns: str, marker_id: int, rgba) -> ImageMarker:
        """A closed LINE_STRIP around a 0-1000 grid box, in pixels of the 640x360 frame."""
        x1, y1, x2, y2 = (float(v) for v in grid_box_to_pixels(box))
        m = ImageMarker(header=Header(stamp=_time(stamp_ns), frame_id=self._camera_frame))
        m.ns, m.id = ns, marker_id
        m.type, m.action = ImageMarker.LINE_STRIP, ImageMarker.ADD
        m.scale = 2.0  # line width, px
        m.outline_color = ColorRGBA(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])
        m.filled = 0
        m.points = [
            Point(x=x, y=y, z=0.0) for x, y in ((x1, y1), (x2, y1), (x2, y2), (x1, y2), (x1, y1))
        ]
        return m


if __name__ == "__main__":
    sys.exit(main())
