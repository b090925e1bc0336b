"""ENU <-> NED conversion, by itself and from both emulated autopilots' telemetry (the
setpoint direction is checked on the wire in test_mavlink_core's square flight)."""

from __future__ import annotations

import math

import pytest
from cosfly_sim.limits import wrap_angle
from cosfly_sim.mavlink.frames import enu_to_ned, ned_to_enu
from mavlink_helpers import AUTOPILOTS, wait_until

# (yaw ENU, yaw NED): east, north, west, south, north-east, south-west
HEADINGS = [
    (0.0, math.pi / 2),
    (math.pi / 2, 0.0),
    (math.pi, -math.pi / 2),
    (-math.pi / 2, -math.pi),  # south: NED yaw pi, wrapped to [-pi, pi)
    (math.pi / 4, math.pi / 4),
    (-3 * math.pi / 4, -3 * math.pi / 4),
]


def angle_close(a: float, b: float, tol: float = 1e-9) -> bool:
    return abs(wrap_angle(a - b)) < tol


@pytest.mark.parametrize(("yaw_enu", "yaw_ned"), HEADINGS)
def test_yaw_conversion_at_headings(yaw_enu, yaw_ned):
    assert angle_close(enu_to_ned(0, 0, 0, yaw_enu)[3], yaw_ned)
    assert angle_close(ned_to_enu(0, 0, 0, yaw_ned)[3], yaw_enu)


def test_position_axes_swap_and_round_trip():
    # 3 m east, 2 m north, 10 m up == 2 m north, 3 m east, 10 m down-negative
    assert enu_to_ned(3.0, 2.0, 10.0, 0.0)[:3] == (2.0, 3.0, -10.0)
    assert ned_to_enu(2.0, 3.0, -10.0, math.pi / 2)[:3] == (3.0, 2.0, 10.0)
    for pose in [(1.5, -7.0, 12.0, 0.3), (-40.0, 2.0, 3.0, -2.9), (0.0, 0.0, 0.0, 3.1)]:
        back = ned_to_enu(*enu_to_ned(*pose))
        assert all(
            math.isclose(a, b, abs_tol=1e-12) for a, b in zip(back[:3], pose[:3], strict=True)
        )
        assert angle_close(back[3], pose[3])


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_reported_pose_yaw_at_headings(autopilot, vehicles, bridges):
    """The vehicle's NED heading comes out of the bridge as the REP-103 ENU yaw."""
    emulator = vehicles(autopilot, start_ned=(4.0, -3.0, 0.0))
    bridge = bridges(emulator)  # not armed: we only read telemetry
    assert wait_until(lambda: bridge.pose() is not None, 10.0)
    pose = bridge.pose()
    assert (pose.x, pose.y, pose.z) == pytest.approx((-3.0, 4.0, 0.0), abs=1e-4)  # east, north, up
    for yaw_enu, yaw_ned in HEADINGS:
        emulator.state.yaw = yaw_ned
        assert wait_until(lambda y=yaw_enu: angle_close(bridge.pose().yaw, y, 1e-5), 3.0), (
            yaw_enu,
            bridge.pose(),
        )
