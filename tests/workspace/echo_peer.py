"""A second process for the contract round-trip test: echoes every contract message back
on ``<topic>/echo`` and answers ResetEpisode by reflecting the request."""

import sys

import rclpy
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy

from cosfly_msgs.msg import EpisodeStatus, TargetTruth, TrackerOutput, WaypointDelta
from cosfly_msgs.srv import ResetEpisode

TOPICS = {
    "/rt/waypoint": WaypointDelta,
    "/rt/truth": TargetTruth,
    "/rt/output": TrackerOutput,
    "/rt/status": EpisodeStatus,
}


class EchoPeer(Node):
    def __init__(self) -> None:
        super().__init__("contract_echo_peer")
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._keep = []
        for topic, msg_type in TOPICS.items():
            pub = self.create_publisher(msg_type, topic + "/echo", qos)
            self._keep.append(self.create_subscription(msg_type, topic, pub.publish, qos))
        self.create_service(ResetEpisode, "/rt/reset", self._reset)
        self.get_logger().info("echo peer ready")

    def _reset(self, request: ResetEpisode.Request, response: ResetEpisode.Response):
        response.ok = True
        response.message = f"{request.suite}|{request.seed}"
        response.episode_id = request.episode_id
        return response


def main() -> int:
    rclpy.init()
    node = EchoPeer()
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
