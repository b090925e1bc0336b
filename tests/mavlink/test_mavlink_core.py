"""The MAVLink bridge core against emulated ArduPilot (GUIDED) and PX4 (OFFBOARD) vehicles."""

from __future__ import annotations

import math
import time

import pytest
from cosfly_sim.limits import wrap_angle
from cosfly_sim.mavlink.protocol import TYPE_MASK_POSITION_YAW
from emulator import mavlink
from mavlink_helpers import AUTOPILOTS, distance, fly_to_rest, wait_until

ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
SET_MODE = mavlink.MAV_CMD_DO_SET_MODE
TAKEOFF = mavlink.MAV_CMD_NAV_TAKEOFF
INTERVAL = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_connect_arm_and_take_off_when_asked(autopilot, flying):
    emulator, bridge = flying(autopilot, takeoff_alt=4.0)
    status = bridge.status()
    assert status.autopilot == autopilot
    assert status.mode == ("GUIDED" if autopilot == "ardupilot" else "OFFBOARD")
    assert emulator.armed and emulator.in_control_mode()
    assert bridge.pose().z == pytest.approx(4.0, abs=0.3)
    assert emulator.companion_heartbeats >= 1
    # both telemetry streams were requested at the configured 25 Hz
    assert emulator.intervals[mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED] == pytest.approx(0.04)
    assert emulator.intervals[mavlink.MAVLINK_MSG_ID_ATTITUDE] == pytest.approx(0.04)
    mode_time = next(t for t, cmd, _ in emulator.commands if cmd == SET_MODE)
    if autopilot == "px4":
        # setpoints streamed for over a second before OFFBOARD was requested, no take-off command
        first = emulator.setpoints[0].t
        assert mode_time - first > 1.0
        assert emulator.commands_of(TAKEOFF) == []
    else:
        (takeoff,) = emulator.commands_of(TAKEOFF)
        assert takeoff[6] == pytest.approx(4.0)
    arm_time = next(t for t, cmd, _ in emulator.commands if cmd == ARM)
    assert arm_time > mode_time  # GUIDED / OFFBOARD first, then arm


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_never_arms_unless_asked(autopilot, vehicles, bridges):
    emulator = vehicles(autopilot)
    bridge = bridges(emulator, arm=False)
    assert wait_until(lambda: bridge.state == "HOLD", 15.0), bridge.status()
    assert emulator.in_control_mode()  # the mode is ours to set, arming is not
    time.sleep(1.0)
    assert emulator.commands_of(ARM) == [] and emulator.commands_of(TAKEOFF) == []
    assert not emulator.armed and emulator.position_enu()[2] == 0.0
    decision = bridge.submit_delta(1.0, 0.0, 0.0, 0.0)
    assert not decision.accepted and "disarmed" in decision.reason


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_fly_a_square_of_deltas(autopilot, flying):
    """Four 5 m legs, turning 0.25 rad counter-clockwise on each: back within 0.5 m, and
    every ENU yaw reaches the autopilot as the NED heading pi/2 - yaw."""
    emulator, bridge = flying(autopilot, takeoff_alt=4.0)
    hover = bridge.target()
    assert fly_to_rest(bridge, emulator, (hover.x, hover.y, hover.z))
    start = bridge.pose().as_tuple()
    corner, yaw = list(start[:3]), start[3]
    for dx, dy in [(5.0, 0.0), (0.0, 5.0), (-5.0, 0.0), (0.0, -5.0)]:
        decision = bridge.submit_delta(dx, dy, 0.0, 0.25)
        assert decision.accepted, decision.reason
        corner, yaw = [corner[0] + dx, corner[1] + dy, corner[2]], wrap_angle(yaw + 0.25)
        assert fly_to_rest(bridge, emulator, corner, tol=0.3), (corner, bridge.pose())
        assert distance(bridge.pose().as_tuple(), corner) < 0.5
        assert abs(wrap_angle(bridge.pose().yaw - yaw)) < 0.01
        sent = emulator.setpoints[-1]
        assert abs(wrap_angle(sent.yaw - (math.pi / 2 - yaw))) < 1e-5
        assert (sent.y, sent.x, -sent.z) == pytest.approx(tuple(corner), abs=0.5)  # NED on the wire
    assert distance(bridge.pose().as_tuple(), start) < 0.5
    streamed = emulator.setpoints_since(0.0)
    assert all(
        s.frame == mavlink.MAV_FRAME_LOCAL_NED and s.type_mask == TYPE_MASK_POSITION_YAW
        for s in streamed
    )
    assert all(math.isfinite(v) for s in streamed for v in (s.x, s.y, s.z, s.yaw))


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_link_loss_stops_setpoints_and_holds_on_reconnect(autopilot, flying):
    emulator, bridge = flying(autopilot, takeoff_alt=4.0, link_timeout_s=1.5)
    before = bridge.pose()
    assert bridge.submit_delta(5.0, 0.0, 0.0, 0.0).accepted
    time.sleep(0.1)
    emulator.link_down = True  # radio gone: no heartbeats, nothing gets through either way
    if autopilot == "ardupilot":
        emulator.close_link()  # and the TCP connection drops
    assert wait_until(lambda: bridge.state == "LINK_LOST", 3.0), bridge.status()
    sent = bridge.counters["setpoints_sent"]
    time.sleep(0.6)
    assert bridge.counters["setpoints_sent"] == sent  # no setpoints while the link is down
    assert bridge.target() is None
    if autopilot == "px4":  # the offboard-loss failsafe put the vehicle into Hold
        assert wait_until(lambda: not emulator.in_control_mode(), 2.0)
    time.sleep(1.0)
    emulator.link_down = False
    assert wait_until(lambda: bridge.state == "HOLD", 15.0), bridge.status()
    at_reconnect = bridge.pose().as_tuple()
    assert bridge.counters["link_losses"] == 1
    # the bridge holds where the vehicle is now, not at the pre-loss target
    target = bridge.target()
    assert distance((target.x, target.y, target.z), at_reconnect) < 0.5
    t = time.monotonic()
    assert wait_until(lambda: len(emulator.setpoints_since(t)) >= 5, 2.0)
    for s in emulator.setpoints_since(t):
        assert distance((s.y, s.x, -s.z), at_reconnect) < 0.5
    if autopilot == "px4":
        old_goal = (before.x + 5.0, before.y, before.z)
        assert distance(at_reconnect, old_goal) > 1.0  # it stopped mid-way and stays there
        assert emulator.in_control_mode()  # OFFBOARD again, holding
    # and a new command flies again
    assert bridge.submit_delta(0.0, 2.0, 0.0, 0.0).accepted
    goal = (at_reconnect[0], at_reconnect[1] + 2.0, at_reconnect[2])
    assert fly_to_rest(bridge, emulator, goal, tol=0.3)


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_non_finite_deltas_refused_and_big_ones_limited(autopilot, flying):
    emulator, bridge = flying(
        autopilot, takeoff_alt=4.0, geofence_radius_m=8.0, geofence_max_alt_m=5.0
    )
    target = bridge.target()
    for bad in [
        (math.nan, 0, 0, 0),
        (0, math.inf, 0, 0),
        (0, 0, -math.inf, 0),
        (0, 0, 0, math.nan),
    ]:
        decision = bridge.submit_delta(*bad)
        assert not decision.accepted and "non-finite" in decision.reason
    assert bridge.target() == target  # unchanged: still holding
    pose = bridge.pose()
    big = bridge.submit_delta(30.0, 0.0, 9.0, 2.0)  # beyond one step of the limits
    assert big.accepted and big.target.limited
    assert big.target.x - pose.x == pytest.approx(5.0, abs=1e-6)  # max_step_xy
    assert big.target.z == pytest.approx(5.0)  # +2 m limited, then the 5 m fence ceiling
    assert big.target.fenced
    assert fly_to_rest(bridge, emulator, (big.target.x, big.target.y, big.target.z))
    further = bridge.submit_delta(5.0, 0.0, 0.0, 0.0)  # 10 m from home: outside the 8 m fence
    assert further.target.fenced and math.hypot(
        further.target.x, further.target.y
    ) == pytest.approx(8.0)
    time.sleep(0.3)
    assert all(math.isfinite(v) for s in emulator.setpoints for v in (s.x, s.y, s.z, s.yaw))


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_bad_input_from_the_vehicle_is_dropped(autopilot, flying):
    """Garbage bytes, malformed frames, NaN telemetry, out-of-order and stale positions:
    counted and dropped, the bridge keeps flying, and no target comes from a bad pose."""
    # This test is about the data, not the link: a stalled test machine (1 Hz heartbeats)
    # must not end it in a link loss, which re-engages holding wherever the vehicle is.
    emulator, bridge = flying(autopilot, takeoff_alt=4.0, pose_timeout_s=0.3, link_timeout_s=5.0)
    for seed in range(5):
        emulator.inject_garbage(300, seed=seed)
        emulator.inject_malformed()
        time.sleep(0.05)
    time.sleep(0.3)
    for _ in range(3):
        emulator.inject_nan_telemetry()
        time.sleep(0.05)
    time.sleep(0.3)
    status = bridge.status()
    assert status.counters["bad_data"] > 0
    assert status.counters["non_finite"] >= 6  # the NaN position / attitude samples
    assert status.state == "HOLD" and status.link_up
    pose = bridge.pose()
    assert pose is not None and all(math.isfinite(v) for v in pose.as_tuple())
    assert distance(pose.as_tuple(), emulator.position_enu()) < 0.3

    # positions from 2 s ago (time_boot_ms going backwards), 100 m away
    truth = emulator.position_enu()
    emulator.send_stale_positions(count=10, age_s=2.0, offset_m=100.0)
    time.sleep(0.2)
    assert bridge.status().counters["out_of_order"] >= 10
    # On a loaded machine the burst can outlast pose_timeout_s: wait for fresh telemetry.
    assert wait_until(lambda: bridge.status().state == "HOLD" and bridge.pose() is not None, 3.0)
    decision = bridge.submit_delta(2.0, 0.0, 0.0, 0.0)
    assert decision.accepted
    assert decision.target.x == pytest.approx(truth[0] + 2.0, abs=0.3)  # the true pose, not +100 m
    assert decision.target.y == pytest.approx(truth[1], abs=0.3)
    target = decision.target
    assert fly_to_rest(bridge, emulator, (target.x, target.y, target.z), tol=0.1)
    assert bridge.status().counters["link_losses"] == 0

    # a position stream that stops: the pose goes stale and no new target is computed
    emulator.freeze_positions = True
    assert wait_until(lambda: bridge.pose() is None, 2.0)
    target = bridge.target()
    refused = bridge.submit_delta(1.0, 0.0, 0.0, 0.0)
    assert not refused.accepted and "stale" in refused.reason
    t = time.monotonic()
    assert wait_until(
        lambda: len(emulator.setpoints_since(t)) >= 3, 2.0
    )  # the last good target streams on
    assert bridge.target() == target
    emulator.freeze_positions = False
    assert wait_until(lambda: bridge.pose() is not None, 2.0)
    assert bridge.submit_delta(1.0, 0.0, 0.0, 0.0).accepted


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_refused_mode_is_a_fault_then_recovers(autopilot, vehicles, bridges):
    emulator = vehicles(autopilot)
    emulator.refuse_modes = True
    bridge = bridges(emulator, arm=True, takeoff_alt=4.0, engage_retry_s=1.0)
    assert wait_until(lambda: bridge.state == "FAULT", 15.0), bridge.status()
    assert "refused" in bridge.status().detail
    assert emulator.commands_of(ARM) == []  # never arms a vehicle that is not in our mode
    assert not bridge.submit_delta(1.0, 0.0, 0.0, 0.0).accepted
    assert bridge.pose() is not None  # still reading telemetry
    emulator.refuse_modes = False
    assert wait_until(lambda: bridge.state == "HOLD", 20.0), bridge.status()
    assert emulator.armed and emulator.in_control_mode()


@pytest.mark.parametrize("autopilot", AUTOPILOTS)
def test_missing_acks_are_retried_and_a_refused_arm_faults(autopilot, vehicles, bridges):
    emulator = vehicles(autopilot)
    emulator.drop_acks = {INTERVAL}  # the intervals are applied but never acknowledged
    emulator.refuse_commands = {ARM}
    bridge = bridges(emulator, arm=True, command_timeout_s=0.2, command_retries=2)
    assert wait_until(lambda: bridge.state == "FAULT", 15.0), bridge.status()
    assert len(emulator.commands_of(INTERVAL)) == 2 * 3  # two streams x (1 + 2 retries)
    assert "arming refused" in bridge.status().detail
    assert len(emulator.commands_of(ARM)) == 1  # a refusal is final: not resent
    assert not emulator.armed
    assert emulator.commands_of(TAKEOFF) == []
