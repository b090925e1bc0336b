"""MAVLink vehicle bridge core: fly an ArduPilot (GUIDED) or PX4 (OFFBOARD) autopilot with
CosFly's waypoint deltas. Pure Python (pymavlink, no rclpy); the ROS shell is
``cosfly_sim.mavlink_bridge_node``."""

from cosfly_sim.mavlink.bridge import BridgeConfig, BridgeStatus, Decision, MavlinkBridge
from cosfly_sim.mavlink.frames import enu_to_ned, ned_to_enu
from cosfly_sim.mavlink.pose import VehiclePose

__all__ = [
    "BridgeConfig",
    "BridgeStatus",
    "Decision",
    "MavlinkBridge",
    "VehiclePose",
    "enu_to_ned",
    "ned_to_enu",
]
