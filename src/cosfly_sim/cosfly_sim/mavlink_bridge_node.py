"""`ros2 run cosfly_sim mavlink_bridge`: the ROS shell over cosfly_sim.mavlink.

Subscribes /cosfly/cmd/waypoint (cosfly_msgs/WaypointDelta, map/ENU) and flies each delta
on an ArduPilot (GUIDED) or PX4 (OFFBOARD) autopilot; publishes the vehicle pose on
/cosfly/uav/pose (geometry_msgs/PoseStamped, map, ENU, REP-103) and the link / control
state on /diagnostics (diagnostic_msgs/DiagnosticArray, 1 Hz and on every change).

Parameters: url ("" = SITL default of the autopilot), autopilot (auto|ardupilot|px4),
arm (false: never arms), takeoff_alt, set_mode, link_timeout_s, setpoint_hz,
telemetry_hz, pose_timeout_s, geofence_radius_m, geofence_min_alt_m, geofence_max_alt_m,
origin_x/y/z (map position of the autopilot's local origin), frame_id.
"""

from __future__ import annotations

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy

from cosfly_msgs.msg import WaypointDelta
from cosfly_sim.conventions import yaw_to_quaternion
from cosfly_sim.mavlink.bridge import (
    FAULT,
    HOLD,
    LINK_LOST,
    TRACKING,
    BridgeConfig,
    BridgeStatus,
    MavlinkBridge,
)
from cosfly_sim.mavlink.pose import VehiclePose
from cosfly_sim.ros_logging import route_to_ros
from cosfly_sim.ros_spin import spin_until_shutdown
from cosfly_sim.topics import TOPIC_CMD, TOPIC_POSE

DIAGNOSTIC_NAME = "cosfly/mavlink_bridge"


class MavlinkBridgeNode(Node):
    def __init__(self):
        super().__init__("mavlink_bridge")
        defaults = BridgeConfig()
        p = self.declare_parameter
        config = BridgeConfig(
            url=p("url", defaults.url).value,
            autopilot=p("autopilot", defaults.autopilot).value,
            arm=p("arm", defaults.arm).value,
            takeoff_alt=float(p("takeoff_alt", defaults.takeoff_alt).value),
            set_mode=p("set_mode", defaults.set_mode).value,
            link_timeout_s=float(p("link_timeout_s", defaults.link_timeout_s).value),
            setpoint_hz=float(p("setpoint_hz", defaults.setpoint_hz).value),
            telemetry_hz=float(p("telemetry_hz", defaults.telemetry_hz).value),
            pose_timeout_s=float(p("pose_timeout_s", defaults.pose_timeout_s).value),
            geofence_radius_m=float(p("geofence_radius_m", defaults.geofence_radius_m).value),
            geofence_min_alt_m=float(p("geofence_min_alt_m", defaults.geofence_min_alt_m).value),
            geofence_max_alt_m=float(p("geofence_max_alt_m", defaults.geofence_max_alt_m).value),
            map_offset=(
                float(p("origin_x", 0.0).value),
                float(p("origin_y", 0.0).value),
                float(p("origin_z", 0.0).value),
            ),
        )
        self.frame_id = p("frame_id", "map").value
        route_to_ros(self, "cosfly.mavlink")

        reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self.pose_pub = self.create_publisher(PoseStamped, TOPIC_POSE, reliable)
        self.diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", reliable)
        self.create_subscription(WaypointDelta, TOPIC_CMD, self._on_waypoint, reliable)
        self.core = MavlinkBridge(
            config, on_pose=self._publish_pose, on_status=self._publish_status
        )
        self.create_timer(1.0, lambda: self._publish_status(self.core.status()))
        self.core.start()

    def _on_waypoint(self, msg: WaypointDelta) -> None:
        if msg.header.frame_id not in ("", self.frame_id):
            self.get_logger().warning(
                f"waypoint delta in frame {msg.header.frame_id!r}, expected {self.frame_id!r}: refused"
            )
            return
        try:
            decision = self.core.submit_delta(msg.dx, msg.dy, msg.dz, msg.dyaw)
        except Exception as exc:  # noqa: BLE001 - never let one command end the node
            self.get_logger().error(f"waypoint delta refused: {type(exc).__name__}: {exc}")
            return
        if not decision.accepted:
            self.get_logger().warning(
                f"waypoint delta refused: {decision.reason}", throttle_duration_sec=1.0
            )

    def _publish_pose(self, pose: VehiclePose) -> None:
        if not self.context.ok():
            return  # shutting down; the core thread may still deliver one more sample
        msg = PoseStamped()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.header.frame_id = self.frame_id
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = pose.x, pose.y, pose.z
        q = msg.pose.orientation
        q.x, q.y, q.z, q.w = yaw_to_quaternion(pose.yaw)
        self.pose_pub.publish(msg)

    def _publish_status(self, status: BridgeStatus) -> None:
        if not self.context.ok():
            return
        if status.state in (HOLD, TRACKING):
            level = DiagnosticStatus.OK
        elif status.state in (LINK_LOST, FAULT):
            level = DiagnosticStatus.ERROR
        else:
            level = DiagnosticStatus.WARN
        entry = DiagnosticStatus(
            level=level,
            name=DIAGNOSTIC_NAME,
            message=f"{status.state}: {status.detail}",
            hardware_id=self.core.link.url,
        )
        values = {
            "state": status.state,
            "autopilot": status.autopilot,
            "mode": status.mode,
            "armed": str(status.armed).lower(),
            "link_up": str(status.link_up).lower(),
            "pose_fresh": str(status.pose_fresh).lower(),
            **{key: str(value) for key, value in status.counters.items()},
        }
        entry.values = [KeyValue(key=k, value=v) for k, v in values.items()]
        array = DiagnosticArray()
        array.header.stamp = self.get_clock().now().to_msg()
        array.status = [entry]
        self.diag_pub.publish(array)

    def destroy_node(self) -> None:
        self.core.stop()
        super().destroy_node()


def main(args=None) -> None:
    rclpy.init(args=args)
    try:
        node = MavlinkBridgeNode()
    except ValueError as exc:  # a bad parameter: say which, and exit instead of a traceback
        rclpy.logging.get_logger("mavlink_bridge").fatal(f"invalid parameters: {exc}")
        rclpy.try_shutdown()
        raise SystemExit(2) from None
    try:
        spin_until_shutdown(node)
    finally:
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()


if __name__ == "__main__":
    main()
