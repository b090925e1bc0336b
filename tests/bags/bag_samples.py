"""Sample contract messages (rclpy objects with non-default values in every field) and a
field-by-field comparison; shared by the bag tests."""

from __future__ import annotations

import math

import numpy as np


def sample_messages(seed: int = 0) -> dict[str, object]:
    """``{msgtype: rclpy message}`` for the 4 contract messages and the service halves."""
    from builtin_interfaces.msg import Time
    from std_msgs.msg import Header

    from cosfly_msgs.msg import EpisodeStatus, TargetTruth, TrackerOutput, WaypointDelta
    from cosfly_msgs.srv import ResetEpisode

    rng = np.random.default_rng(seed)

    def header(frame_id: str = "map") -> Header:
        return Header(
            stamp=Time(sec=int(rng.integers(1, 10_000)), nanosec=int(rng.integers(0, 10**9))),
            frame_id=frame_id,
        )

    def f32(n: int) -> list[float]:
        return [float(np.float32(v)) for v in rng.uniform(-500, 1000, n)]

    wp = WaypointDelta(header=header(), dx=1.25, dy=-2.5, dz=0.125, dyaw=math.radians(-17.0))
    truth = TargetTruth(
        header=header(), frame=41, visible=True, in_view=True, vis_frac=0.75, distance=27.5
    )
    truth.bbox = f32(4)
    truth.pose.position.x, truth.pose.position.y, truth.pose.position.z = 12.5, -3.25, 0.9
    truth.pose.orientation.z, truth.pose.orientation.w = math.sin(0.3), math.cos(0.3)
    out = TrackerOutput(
        header=header(), step=7, visibility=0.625, horizon=8, policy="cosfly-vla", latency_ms=31.5
    )
    out.bbox = f32(4)
    out.action_chunk = f32(32)
    out.executed = f32(4)
    status = EpisodeStatus(
        header=header(),
        episode_id="seen-test-0003",
        suite="seen-test",
        map_family="grid",
        map_seed=123456,
        difficulty="Hard",
        occ_rate=0.3125,
        planned_frames=180,
        frame=55,
        step=11,
        state=EpisodeStatus.COLLISION,
    )
    req = ResetEpisode.Request(suite="unseen-test", episode_id="", seed=4242)
    res = ResetEpisode.Response(
        ok=True, message="reset to unseen-test-0001", episode_id="unseen-test-0001"
    )
    return {
        "cosfly_msgs/msg/WaypointDelta": wp,
        "cosfly_msgs/msg/TargetTruth": truth,
        "cosfly_msgs/msg/TrackerOutput": out,
        "cosfly_msgs/msg/EpisodeStatus": status,
        "cosfly_msgs/srv/ResetEpisode_Request": req,
        "cosfly_msgs/srv/ResetEpisode_Response": res,
    }


def assert_same_fields(ros_msg, other, path: str = "msg") -> None:
    """Compare an rclpy message field by field with a rosbags/mcap-decoded object."""
    fields = ros_msg.get_fields_and_field_types()
    assert fields, path
    for name, ftype in fields.items():
        want, have = getattr(ros_msg, name), getattr(other, name)
        where = f"{path}.{name}"
        if hasattr(want, "get_fields_and_field_types"):
            assert_same_fields(want, have, where)
        elif isinstance(want, (str, bool, int)) and not isinstance(want, float):
            assert want == have, where
        else:
            # rclpy keeps float32 fields as Python floats; compare at the wire precision.
            dtype = np.float32 if "float" in ftype and "double" not in ftype else np.float64
            np.testing.assert_array_equal(
                np.asarray(want, dtype), np.asarray(have, dtype), err_msg=where
            )
