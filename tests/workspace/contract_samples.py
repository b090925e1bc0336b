"""Contract messages with every field set to a non-default value, and a deep comparison."""

from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Point, Pose, Quaternion
from std_msgs.msg import Header

from cosfly_msgs.msg import EpisodeStatus, TargetTruth, TrackerOutput, WaypointDelta


def _header(sec: int, frame_id: str = "map") -> Header:
    return Header(stamp=Time(sec=sec, nanosec=500_000_000), frame_id=frame_id)


def sample_messages() -> list:
    return [
        WaypointDelta(header=_header(12), dx=1.25, dy=-2.5, dz=0.375, dyaw=-0.3125),
        TargetTruth(
            header=_header(13, "uav/camera_optical"),
            frame=27,
            visible=True,
            in_view=True,
            vis_frac=0.625,  # exactly representable in float32
            distance=27.5,
            bbox=np.array([412.0, 300.5, 440.25, 381.0], np.float32),
            pose=Pose(
                position=Point(x=10.5, y=-3.25, z=0.875),
                orientation=Quaternion(x=0.0, y=0.0, z=0.38268343, w=0.92387953),
            ),
        ),
        TrackerOutput(
            header=_header(14),
            step=5,
            bbox=np.array([1.0, 2.0, 3.0, 4.0], np.float32),
            visibility=0.75,
            horizon=8,
            action_chunk=np.arange(32, dtype=np.float32) / 8.0 - 2.0,
            executed=np.array([0.5, -0.25, 0.125, 0.0625], np.float32),
            policy="cosfly-vla",
            latency_ms=17.5,
        ),
        EpisodeStatus(
            header=_header(15),
            episode_id="seen-test-0003",
            suite="seen-test",
            map_family="downtown",
            map_seed=4242,
            difficulty="Hard",
            occ_rate=0.25,
            planned_frames=180,
            frame=55,
            step=10,
            state=EpisodeStatus.COLLISION,
        ),
    ]


def assert_msgs_equal(expected, actual, path: str = "") -> None:
    """Compare two ROS messages field by field, recursing into nested messages."""
    assert type(expected) is type(actual), f"{path}: {type(expected)} != {type(actual)}"
    for field in expected.get_fields_and_field_types():
        a, b = getattr(expected, field), getattr(actual, field)
        where = f"{path}.{field}" if path else f"{type(expected).__name__}.{field}"
        if hasattr(a, "get_fields_and_field_types"):
            assert_msgs_equal(a, b, where)
        elif isinstance(a, (np.ndarray, list, tuple)) or hasattr(a, "typecode"):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=where)
        else:
            assert a == b, f"{where}: {a!r} != {b!r}"
