"""The whole loop on autopilot dynamics, every part a real process over DDS:

tracker (policy servo) -> /cosfly/cmd/waypoint -> mavlink_bridge -> MAVLink -> emulated
ArduPilot -> LOCAL_POSITION_NED/ATTITUDE -> mavlink_bridge -> /cosfly/uav/pose -> sim
bridge (vehicle:=external) renders camera + truth at that pose -> tracker.
"""

from __future__ import annotations

import math

import pytest
import rclpy  # noqa: E402,F401  (a missing ROS install must fail, not skip)
from cosfly_sim.limits import wrap_angle  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PoseStamped  # noqa: E402
from mavlink_helpers import distance  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data  # noqa: E402

from cosfly_msgs.msg import EpisodeStatus, TrackerOutput  # noqa: E402

E2E_FRAMES = 15  # the pre-roll plus 2 executed decision steps: 7.5 s of real time
RELIABLE = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)


@pytest.fixture(scope="module")
def episode(tmp_path_factory):
    from cosfly_sim.env import TrackingEnv
    from cosfly_sim.generation import sample_spec
    from cosfly_sim.suites import SUITE_VERSION, Suite

    env = TrackingEnv(render=False)
    spec = sample_spec(env, "seen-test", "downtown", 0, 1, planned_frames=E2E_FRAMES)
    path = tmp_path_factory.mktemp("suite") / "mavlink-e2e.json"
    Suite("mavlink-e2e", SUITE_VERSION, [spec]).save(path)
    return path, spec


def _state(diags: list) -> dict:
    for array in reversed(diags):
        for status in array.status:
            if status.name == "cosfly/mavlink_bridge":
                return {kv.key: kv.value for kv in status.values}
    return {}


def _pose4(msg: PoseStamped) -> tuple[float, float, float, float]:
    p, q = msg.pose.position, msg.pose.orientation
    return p.x, p.y, p.z, 2.0 * math.atan2(q.z, q.w)


def test_tracker_flies_the_emulated_autopilot_through_the_sim(episode, launch, ros_node, vehicles):
    path, spec = episode
    x0, y0, z0, yaw0 = spec.start_pose
    # The autopilot's home is the episode's start position on the ground, facing its start yaw.
    emulator = vehicles("ardupilot", start_yaw_ned=wrap_angle(math.pi / 2 - yaw0))
    got = {"diag": [], "status": [], "out": [], "render": []}
    ros_node.create_subscription(DiagnosticArray, "/diagnostics", got["diag"].append, RELIABLE)
    ros_node.create_subscription(
        EpisodeStatus, "/cosfly/episode/status", got["status"].append, RELIABLE
    )
    ros_node.create_subscription(
        TrackerOutput, "/cosfly/tracker/output", got["out"].append, RELIABLE
    )
    ros_node.create_subscription(
        PoseStamped, "/cosfly/sim/render_pose", got["render"].append, qos_profile_sensor_data
    )

    mavlink_bridge = launch(
        "cosfly_sim",
        "mavlink_bridge",
        params={
            "url": emulator.url,
            "autopilot": "ardupilot",
            "arm": True,
            "takeoff_alt": z0,
            "origin_x": x0,
            "origin_y": y0,
        },
    )
    assert ros_node.spin_until(lambda: _state(got["diag"]).get("state") == "HOLD", 45.0), (
        mavlink_bridge.log()
    )

    def at_start() -> bool:  # the take-off ends at 95 % of the altitude; the hold finishes it
        ex, ey, ez, eyaw = emulator.position_enu()
        return (
            distance((ex + x0, ey + y0, ez), (x0, y0, z0)) < 0.3
            and abs(wrap_angle(eyaw - yaw0)) < 0.01
        )

    assert ros_node.spin_until(at_start, 10.0), emulator.position_enu()

    tracker = launch(
        "cosfly_policy",
        "tracker",
        "--ros-args",
        "-r",
        "/cosfly/uav/pose:=/cosfly/sim/render_pose",  # the pose each frame was rendered at
        params={"policy": "servo"},
    )
    sim = launch(
        "cosfly_sim",
        "bridge",
        params={
            "suite": str(path),
            "episode": spec.episode_id,
            "vehicle": "external",
            "realtime_factor": 1.0,  # the autopilot flies in real time
            "wait_for_subscribers": 1,
        },
    )
    ended = ros_node.spin_until(
        lambda: any(s.state != EpisodeStatus.RUNNING for s in got["status"]), 120.0
    )
    assert ended, sim.log()[-3000:] + tracker.log()[-3000:]
    ros_node.spin_until(lambda: False, 1.0)  # the last outputs and diagnostics

    assert got["status"][-1].state == EpisodeStatus.DONE
    assert got["status"][-1].frame == E2E_FRAMES
    outputs = got["out"]
    assert [o.step for o in outputs] == [0, 1], tracker.log()[-3000:]
    state = _state(got["diag"])
    assert int(state["commands_accepted"]) == 2 and int(state["commands_refused"]) == 0, state
    assert state["state"] == "TRACKING" and state["link_up"] == "true"

    # The sim rendered every frame at the autopilot's pose: at the start pose first, and
    # where the emulator is at the end (it moves slowly, < 2 m/s, between two samples).
    render = [_pose4(p) for p in got["render"]]
    assert len(render) >= E2E_FRAMES - 2  # best-effort: a frame may be dropped
    assert distance(render[0], (x0, y0, z0)) < 0.5
    ex, ey, ez, _ = emulator.position_enu()
    assert distance(render[-1], (ex + x0, ey + y0, ez)) < 1.5
    # Each executed delta reached the autopilot as a new absolute target near pose + delta.
    targets = {(round(s.y, 2), round(s.x, 2), round(-s.z, 2)) for s in emulator.setpoints}
    assert len(targets) >= 3  # the hold plus one per decision
    for out in outputs:
        assert all(math.isfinite(v) for v in out.executed)
