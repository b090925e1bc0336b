"""``ros2 run cosfly_sim bridge``: the simulator on the ROS graph (DESIGN.md section 2).

A thin shell over ``bridge_core.BridgeCore``: parameters -> BridgeConfig, a wall-clock
timer calls ``core.tick()``, the returned events become messages, commands / resets /
external poses go into the core. Publishes the camera, camera info, UAV pose, target truth,
episode status, expert path, prompt and /clock; serves /cosfly/sim/reset.

Extra (ours): in external-vehicle mode ``/cosfly/sim/render_pose`` (PoseStamped, frame
stamps) is the vehicle pose each frame was rendered at, since ``/cosfly/uav/pose`` then
belongs to the MAVLink bridge. ``/cosfly/sim/expert_chunk`` (cosfly_msgs/TrackerOutput, reliable, transient
local depth 1) carries the privileged expert's chunk for the awaited decision, stamped with
the decision time; the expert node and the tracker's ``policy:=expert`` answer from it. It
is computed only when someone subscribes (parameter ``expert_chunk``: auto | on | off).

Parameters (see BridgeConfig for the core's): suite, episode, episodes, mode, realtime_factor,
autostart, vehicle, lockstep_timeout_s, wait_for_policy, wait_for_subscribers,
start_delay_s, expert_chunk, exit_when_done, clock_hz.
"""

from __future__ import annotations

import functools
import signal
import sys
import time
from dataclasses import fields

import rclpy
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import String

from cosfly_msgs.msg import EpisodeStatus, TargetTruth, TrackerOutput, WaypointDelta
from cosfly_msgs.srv import ResetEpisode
from cosfly_sim import ros_convert as rc
from cosfly_sim.bridge_core import (
    BridgeConfig,
    BridgeCore,
    ClockOut,
    DecisionOut,
    EpisodeBegin,
    FrameOut,
    StatusOut,
    Verdict,
)
from cosfly_sim.limits import FRAME_DT
from cosfly_sim.ros_logging import route_to_ros
from cosfly_sim.topics import (  # noqa: F401  (re-exported for the tests)
    SERVICE_RESET,
    TOPIC_CAMERA_INFO,
    TOPIC_CMD,
    TOPIC_EXPERT_CHUNK,
    TOPIC_IMAGE,
    TOPIC_PATH,
    TOPIC_POSE,
    TOPIC_PROMPT,
    TOPIC_RENDER_POSE,
    TOPIC_STATUS,
    TOPIC_TRUTH,
)

RELIABLE_10 = QoSProfile(
    depth=10, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST
)
LATCHED_1 = QoSProfile(
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
    history=HistoryPolicy.KEEP_LAST,
)
# Lockstep: a lost frame breaks the episode, so sensors go reliable (best-effort
# subscribers still match a reliable publisher). Depth covers a whole step's burst.
SENSOR_LOCKSTEP = QoSProfile(
    depth=10, reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST
)


def _declare(node: Node, name: str, default):
    """Declare a parameter that accepts any type on the command line (``-p x:=8`` gives an
    int for a float parameter, ``-p x:=off`` a bool for a string one) and coerce it to the
    default's type; a value that does not convert is logged and replaced by the default."""
    descriptor = ParameterDescriptor(dynamic_typing=True)
    value = node.declare_parameter(name, default, descriptor).value
    kind = type(default)
    try:
        if kind is bool:
            if isinstance(value, str):
                if value.lower() not in ("true", "false", "1", "0", "yes", "no", "on", "off"):
                    raise ValueError(value)
                return value.lower() in ("true", "1", "yes", "on")
            return bool(value)
        if kind is str and isinstance(value, bool):
            return "on" if value else "off"
        return kind(value)
    except (TypeError, ValueError):
        node.get_logger().error(
            f"parameter {name}: cannot use {value!r} as {kind.__name__}; using {default!r}"
        )
        return default


def _declare_config(node: Node) -> BridgeConfig:
    """Declare one parameter per BridgeConfig field; invalid values fall back to the default."""
    defaults = BridgeConfig()
    values = {
        f.name: _declare(node, f.name, getattr(defaults, f.name)) for f in fields(BridgeConfig)
    }
    config = BridgeConfig(**values)
    for f in fields(BridgeConfig):
        try:
            BridgeConfig(**{f.name: values[f.name]}).validate()
        except ValueError as exc:
            node.get_logger().error(f"bad parameter, {exc}; using {getattr(defaults, f.name)!r}")
            setattr(config, f.name, getattr(defaults, f.name))
    return config


def _guarded(callback):
    """Log an exception in a callback instead of letting it take the node down."""

    @functools.wraps(callback)
    def wrapper(self, *args):
        try:
            return callback(self, *args)
        except Exception as exc:
            self.get_logger().error(f"{callback.__name__}: {type(exc).__name__}: {exc}")
            return args[-1] if callback.__name__ == "_on_reset" else None

    return wrapper


class BridgeNode(Node):
    def __init__(self, env=None, suite_loader=None, suite_validator=None):
        super().__init__("cosfly_sim_bridge")
        self.config = _declare_config(self)
        self.wait_for_policy = _declare(self, "wait_for_policy", True)
        self.wait_for_subscribers = _declare(self, "wait_for_subscribers", 0)
        self.start_delay_s = _declare(self, "start_delay_s", 0.5)
        self.expert_chunk_mode = _declare(self, "expert_chunk", "auto")
        if self.expert_chunk_mode not in ("auto", "on", "off"):
            self.get_logger().error(
                f"parameter expert_chunk: expected auto, on or off, got "
                f"{self.expert_chunk_mode!r}; using auto"
            )
            self.expert_chunk_mode = "auto"
        self.exit_when_done = _declare(self, "exit_when_done", False)
        self.clock_period = 1.0 / max(_declare(self, "clock_hz", 50.0), 1.0)

        route_to_ros(self, "cosfly_sim.bridge")

        self.get_logger().info("building the simulator...")
        self.core = BridgeCore(
            self.config, env=env, suite_loader=suite_loader, suite_validator=suite_validator
        )
        external = self.config.vehicle == "external"
        sensor_qos = qos_profile_sensor_data if self.config.paced else SENSOR_LOCKSTEP

        self.pub_image = self.create_publisher(Image, TOPIC_IMAGE, sensor_qos)
        self.pub_info = self.create_publisher(CameraInfo, TOPIC_CAMERA_INFO, sensor_qos)
        self.pub_truth = self.create_publisher(TargetTruth, TOPIC_TRUTH, sensor_qos)
        self.pub_pose = (
            None if external else self.create_publisher(PoseStamped, TOPIC_POSE, sensor_qos)
        )
        self.pub_status = self.create_publisher(EpisodeStatus, TOPIC_STATUS, RELIABLE_10)
        self.pub_path = self.create_publisher(Path, TOPIC_PATH, LATCHED_1)
        self.pub_prompt = self.create_publisher(String, TOPIC_PROMPT, LATCHED_1)
        self.pub_clock = self.create_publisher(ClockMsg, "/clock", RELIABLE_10)
        self.pub_expert = self.create_publisher(TrackerOutput, TOPIC_EXPERT_CHUNK, LATCHED_1)
        if external:
            # The vehicle's pose comes from the MAVLink bridge; commands go to it, not here.
            # The pose each frame was rendered at goes out stamped with the frame's time.
            self.pub_render_pose = self.create_publisher(PoseStamped, TOPIC_RENDER_POSE, sensor_qos)
            self.create_subscription(
                PoseStamped, TOPIC_POSE, self._on_pose, qos_profile_sensor_data
            )
        else:
            self.create_subscription(WaypointDelta, TOPIC_CMD, self._on_command, RELIABLE_10)
        self.create_service(ResetEpisode, SERVICE_RESET, self._on_reset)

        for problem in self.core.plan_sequence():
            self.get_logger().error(problem)
        if self.core.queue:
            ids = ", ".join(s.episode_id for s in self.core.queue)
            self.get_logger().info(f"{self._mode_text()}: episodes to run: {ids}")
        else:
            self.get_logger().warning("no episode queued; waiting for /cosfly/sim/reset")

        self._conditions_since: float | None = None
        self._waiting_logged = False
        self._pose_wait_logged = False
        self._expert_published: tuple[int, int] | None = None
        self._last_clock_wall = 0.0
        self._last_pose_warn = 0.0
        self.done = False
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(0.01, self._tick, clock=steady)

    def _mode_text(self) -> str:
        c = self.config
        if c.vehicle == "external":
            return f"external vehicle (pose from {TOPIC_POSE}), x{c.realtime_factor:g} real time"
        if c.mode == "free":
            return f"free-running x{c.realtime_factor:g} real time"
        return "lockstep"

    # ------------------------------------------------------------------ inputs

    @_guarded
    def _on_command(self, msg: WaypointDelta) -> None:
        verdict, text = self.core.on_command(rc.stamp_ns(msg.header.stamp), rc.delta_from_msg(msg))
        if verdict is not Verdict.ACCEPTED:
            self.get_logger().warning(text)
        if verdict in (Verdict.ACCEPTED, Verdict.REJECTED) and self.config.mode == "lockstep":
            self._tick()  # fly (or hold) now instead of at the next timer tick

    @_guarded
    def _on_pose(self, msg: PoseStamped) -> None:
        if msg.header.frame_id not in ("", rc.MAP_FRAME):
            self.get_logger().warning(
                f"pose in frame {msg.header.frame_id!r}, expected {rc.MAP_FRAME!r}; ignored",
                throttle_duration_sec=5.0,
            )
            return
        problem = self.core.on_external_pose(rc.pose4_from_msg(msg.pose))
        if problem:
            self.get_logger().warning(problem, throttle_duration_sec=5.0)

    @_guarded
    def _on_reset(self, request: ResetEpisode.Request, response: ResetEpisode.Response):
        ok, message, episode_id = self.core.request_reset(
            request.suite, request.episode_id, int(request.seed)
        )
        response.ok, response.message, response.episode_id = ok, message, episode_id
        text = f"reset ({request.suite!r}, {request.episode_id!r}, seed {request.seed}): {message}"
        # rclpy forbids one call site logging at two severities, hence two calls.
        if ok:
            self.get_logger().info(text)
        else:
            self.get_logger().error(text)
        return response

    # ------------------------------------------------------------------ the loop

    def _start_conditions_met(self) -> bool:
        waits = []
        lockstep_internal = self.config.mode == "lockstep" and self.config.vehicle == "internal"
        if self.wait_for_policy and lockstep_internal and self.count_publishers(TOPIC_CMD) < 1:
            waits.append(f"a policy publishing {TOPIC_CMD}")
        if self.wait_for_subscribers > 0:
            pubs = [self.pub_truth, self.pub_status]
            if self.config.render:
                pubs.append(self.pub_image)
            short = [
                p.topic_name for p in pubs if p.get_subscription_count() < self.wait_for_subscribers
            ]
            if short:
                waits.append(f"{self.wait_for_subscribers} subscriber(s) on {', '.join(short)}")
        if waits:
            if not self._waiting_logged:
                self.get_logger().info("autostart waits for " + "; ".join(waits))
                self._waiting_logged = True
            self._conditions_since = None
            return False
        now = time.monotonic()
        if self._conditions_since is None:
            self._conditions_since = now
        # Discovery is not matching: give the other side a moment to match our writers.
        return now - self._conditions_since >= self.start_delay_s

    def _tick(self) -> None:
        if self.done:
            return
        core = self.core
        if (
            self.config.autostart
            and not core.started
            and core.queue
            and self._start_conditions_met()
        ):
            core.start()
        if (
            self.config.vehicle == "external"
            and core.running
            and not core.has_external_pose
            and not self._pose_wait_logged
        ):
            self.get_logger().info(f"waiting for the vehicle's first pose on {TOPIC_POSE}")
            self._pose_wait_logged = True
        try:
            events = core.tick()
        except Exception as exc:  # a fault in the sim must not take the node down
            self.get_logger().error(f"simulator fault: {type(exc).__name__}: {exc}")
            events = core.abort(f"fault: {exc}")
        self._publish(events)
        self._publish_expert_chunk()
        if (
            self.config.vehicle == "external"
            and core.running
            and core.has_external_pose
            and core.external_pose_age() > 2.0
            and time.monotonic() - self._last_pose_warn > 5.0
        ):
            self._last_pose_warn = time.monotonic()
            self.get_logger().warning(
                f"no vehicle pose for {core.external_pose_age():.1f} s; rendering at the last one"
            )
        if self.exit_when_done and core.started and not core.running and not core.queue:
            self.get_logger().info(f"all episodes finished: {core.finished}")
            self.done = True

    def _publish(self, events) -> None:
        for event in events:
            if isinstance(event, ClockOut):
                now = time.monotonic()
                if now - self._last_clock_wall >= self.clock_period:
                    self._last_clock_wall = now
                    self.pub_clock.publish(rc.clock_msg(event.stamp))
            elif isinstance(event, FrameOut):
                self._publish_frame(event)
            elif isinstance(event, StatusOut):
                self.pub_status.publish(
                    rc.status_msg(event.spec, event.frame, event.step, event.state, event.stamp)
                )
            elif isinstance(event, EpisodeBegin):
                self.camera = event.camera
                self.pub_prompt.publish(String(data=event.spec.prompt))
                self.pub_path.publish(rc.path_msg(event.expert_path, FRAME_DT))
            elif isinstance(event, DecisionOut):
                pass  # the expert chunk for it goes out in _publish_expert_chunk

    def _publish_frame(self, event: FrameOut) -> None:
        record = event.record
        stamp = record.stamp
        self._last_clock_wall = time.monotonic()
        self.pub_clock.publish(rc.clock_msg(stamp))
        if record.image is not None:
            self.pub_image.publish(rc.image_msg(record.image, stamp))
        self.pub_info.publish(rc.camera_info_msg(self.camera, stamp))
        pose = rc.pose_stamped_msg(record.uav_pose, stamp)
        if event.publish_pose and self.pub_pose is not None:
            self.pub_pose.publish(pose)
        elif self.config.vehicle == "external":
            self.pub_render_pose.publish(pose)
        self.pub_truth.publish(rc.truth_msg(record.truth))

    def _publish_expert_chunk(self) -> None:
        if self.expert_chunk_mode == "off":
            return
        core = self.core
        if not core.running or core.episode.awaiting is None:
            return
        key = (core.episodes_begun, core.episode.awaiting)
        if key == self._expert_published:
            return
        if self.expert_chunk_mode == "auto" and self.pub_expert.get_subscription_count() == 0:
            return
        decision = core.expert_decision()
        if decision is None:
            return
        self._expert_published = key
        chunk = decision.chunk
        self.pub_expert.publish(
            rc.tracker_output_msg(
                decision.stamp,
                decision.step,
                decision.truth_bbox,
                float(decision.truth_visible),
                chunk,
                chunk[0],
                "expert-privileged",
                0.0,
            )
        )

    def shutdown(self) -> None:
        """Report a running episode as ABORTED before the node goes away."""
        self._publish(self.core.shutdown())


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def _help_text() -> str:
    defaults = BridgeConfig()
    extra = {
        "wait_for_policy": "True (lockstep autostart waits for a publisher on /cosfly/cmd/waypoint)",
        "wait_for_subscribers": "0 (autostart waits for N subscribers on truth, status, image)",
        "start_delay_s": "0.5 (wall seconds after the start conditions hold)",
        "expert_chunk": "auto (publish /cosfly/sim/expert_chunk: auto = when subscribed, on, off)",
        "exit_when_done": "False (exit after the episode sequence)",
        "clock_hz": "50.0 (free mode: /clock rate between frames, wall Hz)",
    }
    lines = [
        __doc__.strip(),
        "",
        "usage: ros2 run cosfly_sim bridge --ros-args -p NAME:=VALUE ...",
        "",
    ]
    lines += [f"  {f.name} = {getattr(defaults, f.name)!r}" for f in fields(BridgeConfig)]
    lines += [f"  {name} = {text}" for name, text in extra.items()]
    return "\n".join(lines)


def main(args: list[str] | None = None, **node_kwargs) -> int:
    argv = sys.argv[1:] if args is None else args
    if "-h" in argv or "--help" in argv:
        print(_help_text())
        return 0
    # Our own handlers (not rclpy's) so a SIGINT/SIGTERM still lets us publish ABORTED; set
    # explicitly because a process started in the background may inherit SIGINT ignored.
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _interrupt)
    node = None
    try:
        node = BridgeNode(**node_kwargs)
        while rclpy.ok() and not node.done:
            rclpy.spin_once(node, timeout_sec=0.05)
    except KeyboardInterrupt:
        pass
    finally:
        if node is not None:
            try:
                node.shutdown()
                time.sleep(0.2)  # let the ABORTED status leave
            except Exception as exc:
                node.get_logger().error(f"shutdown: {exc}")
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
