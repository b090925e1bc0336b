"""`ros2 run cosfly_sim mavlink_bridge` as a real process over DDS, flying the emulator."""

from __future__ import annotations

import math
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped
from mavlink_helpers import distance
from rclpy.qos import QoSProfile, ReliabilityPolicy

from cosfly_msgs.msg import WaypointDelta


def _bridge_status(diags: list) -> DiagnosticStatus | None:
    for array in reversed(diags):
        for status in array.status:
            if status.name == "cosfly/mavlink_bridge":
                return status
    return None


def _value(status: DiagnosticStatus, key: str) -> str:
    return next(kv.value for kv in status.values if kv.key == key)


def _state(diags: list) -> str:
    status = _bridge_status(diags)
    return _value(status, "state") if status else ""


def test_node_flies_the_emulator_over_dds(launch, ros_node, vehicles):
    emulator = vehicles("px4")
    process = launch(
        "cosfly_sim",
        "mavlink_bridge",
        params={
            "url": emulator.url,
            "autopilot": "px4",
            "arm": True,
            "takeoff_alt": 4.0,
            "link_timeout_s": 1.5,
        },
    )
    reliable = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    poses: list[PoseStamped] = []
    diags: list[DiagnosticArray] = []
    ros_node.create_subscription(PoseStamped, "/cosfly/uav/pose", poses.append, reliable)
    ros_node.create_subscription(DiagnosticArray, "/diagnostics", diags.append, reliable)
    publisher = ros_node.create_publisher(WaypointDelta, "/cosfly/cmd/waypoint", reliable)

    assert ros_node.spin_until(lambda: _state(diags) == "HOLD", 30.0), (
        _state(diags),
        process.log()[-3000:],
    )
    assert emulator.armed and emulator.in_control_mode()
    pose = poses[-1]
    assert pose.header.frame_id == "map"
    assert abs(pose.pose.position.z - 4.0) < 0.3
    yaw = 2.0 * math.atan2(pose.pose.orientation.z, pose.pose.orientation.w)
    assert abs(math.remainder(yaw - emulator.position_enu()[3], 2 * math.pi)) < 0.01

    def send(dx, dy, dz, dyaw):
        msg = WaypointDelta()
        msg.header.frame_id = "map"
        msg.header.stamp = ros_node.get_clock().now().to_msg()
        msg.dx, msg.dy, msg.dz, msg.dyaw = dx, dy, dz, dyaw
        publisher.publish(msg)

    start = (pose.pose.position.x, pose.pose.position.y, pose.pose.position.z)
    goal = (start[0] + 3.0, start[1] - 2.0, start[2])
    send(3.0, -2.0, 0.0, 0.3)

    def near_goal() -> bool:
        p = poses[-1].pose.position
        return distance((p.x, p.y, p.z), goal) < 0.3

    assert ros_node.spin_until(near_goal, 15.0), poses[-1]
    assert _state(diags) == "TRACKING"

    send(math.nan, 0.0, 0.0, 0.0)  # refused by the node, which keeps running
    assert ros_node.spin_until(
        lambda: int(_value(_bridge_status(diags), "commands_refused")) >= 1, 3.0
    )
    assert process.alive()
    assert all(math.isfinite(v) for s in emulator.setpoints for v in (s.x, s.y, s.z, s.yaw))

    emulator.link_down = True
    assert ros_node.spin_until(lambda: _state(diags) == "LINK_LOST", 5.0)
    assert _bridge_status(diags).level == DiagnosticStatus.ERROR
    time.sleep(0.5)
    emulator.link_down = False
    assert ros_node.spin_until(lambda: _state(diags) == "HOLD", 20.0), process.log()[-3000:]
    assert process.alive()


def test_node_refuses_bad_parameters_with_a_clear_error(launch):
    process = launch("cosfly_sim", "mavlink_bridge", params={"autopilot": "betaflight"})
    assert process.proc.wait(timeout=30) == 2
    assert "invalid parameters" in process.log() and "betaflight" in process.log()
