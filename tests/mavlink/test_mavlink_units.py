"""Pure pieces of the bridge without a link: pose freshness and order, geofence and step
limits, the command/ACK protocol, mode codecs."""

from __future__ import annotations

import math
import threading
import time

import pytest
from cosfly_sim.mavlink.commands import CommandClient
from cosfly_sim.mavlink.pose import PoseTracker
from cosfly_sim.mavlink.protocol import is_control_mode, mode_name, px4_custom_mode
from cosfly_sim.mavlink.setpoint import Geofence, limit_step, target_from_delta
from pymavlink.dialects.v20 import ardupilotmega as mavlink


def position(t_ms, x=1.0, y=2.0, z=-3.0):
    return mavlink.MAVLink_local_position_ned_message(t_ms, x, y, z, 0, 0, 0)


def attitude(t_ms, yaw=0.0):
    return mavlink.MAVLink_attitude_message(t_ms, 0, 0, yaw, 0, 0, 0)


def test_pose_is_enu_fresh_and_in_order():
    tracker = PoseTracker(max_age_s=0.5, max_skew_s=0.5, map_offset=(10.0, 20.0, 0.0))
    assert tracker.latest(0.0) is None  # nothing yet
    assert tracker.update_position(position(1000), now=0.0)
    assert tracker.latest(0.0) is None  # no attitude yet
    assert tracker.update_attitude(attitude(1000, yaw=0.0), now=0.0)  # facing north
    pose = tracker.latest(0.1)
    assert (pose.x, pose.y, pose.z, pose.yaw) == pytest.approx((12.0, 21.0, 3.0, math.pi / 2))
    assert tracker.latest(0.6) is None  # older than max_age_s: stale
    assert not tracker.update_position(position(900, x=50.0), now=0.2)  # backwards: dropped
    assert not tracker.update_position(position(1000, x=50.0), now=0.2)  # repeated: dropped
    assert tracker.counters.out_of_order == 2
    assert tracker.latest(0.2).y == pytest.approx(21.0)
    assert tracker.update_position(position(2000), now=0.3)
    assert tracker.latest(0.3) is None  # position and attitude 1 s apart in vehicle time
    assert not tracker.update_position(position(3000, x=math.nan), now=0.3)
    assert tracker.counters.non_finite == 1


def test_pose_tracker_accepts_a_rebooted_clock_after_a_run():
    tracker = PoseTracker()
    tracker.update_position(position(100_000), now=0.0)
    accepted = [tracker.update_position(position(10 + i), now=0.0) for i in range(40)]
    assert not any(accepted[:39]) and accepted[39]


def test_geofence_clips_horizontally_and_vertically():
    fence = Geofence(home_x=5.0, home_y=0.0, home_z=1.0, radius=10.0, min_alt=3.0, max_alt=20.0)
    assert fence.clip(8.0, 4.0, 11.0) == ((8.0, 4.0, 11.0), False)
    (x, y, z), clipped = fence.clip(25.0, 0.0, 30.0)
    assert clipped and (x, y, z) == pytest.approx((15.0, 0.0, 21.0))
    assert fence.clip(5.0, 0.0, 2.0) == ((5.0, 0.0, 4.0), True)


def test_step_limits_and_targets():
    step, limited = limit_step(6.0, 8.0, -3.0, 1.0)  # 10 m, -3 m, 57 deg in one step
    assert limited
    assert math.hypot(step[0], step[1]) == pytest.approx(5.0) and step[0] / step[
        1
    ] == pytest.approx(0.75)
    assert step[2] == pytest.approx(-2.0) and step[3] == pytest.approx(math.radians(30.0))
    assert limit_step(1.0, 1.0, 0.5, 0.1) == ((1.0, 1.0, 0.5, pytest.approx(0.1)), False)
    fence = Geofence(radius=100.0)
    target = target_from_delta((0.0, 0.0, 10.0, 3.0), (1.0, 0.0, 0.0, 0.5), fence)
    assert target.yaw == pytest.approx(3.5 - 2 * math.pi)  # wrapped
    with pytest.raises(ValueError):
        target_from_delta((0.0, 0.0, 10.0, 0.0), (math.nan, 0.0, 0.0, 0.0), fence)


def test_mode_codecs():
    offboard = px4_custom_mode(6)
    assert (
        offboard == 6 << 16
        and is_control_mode("px4", offboard)
        and mode_name("px4", offboard) == "OFFBOARD"
    )
    hold = px4_custom_mode(4, 3)
    assert mode_name("px4", hold) == "AUTO.LOITER" and not is_control_mode("px4", hold)
    assert is_control_mode("ardupilot", 4) and mode_name("ardupilot", 5) == "LOITER"


SILENCE_S = 0.5


class _Autopilot:
    """Answers COMMAND_LONGs on a thread, the way a test script tells it to."""

    def __init__(self, answers, timeout_s: float = 0.5):
        self.answers = list(answers)  # per attempt: None (no ACK), a result, or a list of
        self.sent = []  # results where None is SILENCE_S of silence
        self.client = CommandClient(self._send, timeout_s=timeout_s, retries=2)

    def _send(self, msg):
        self.sent.append(msg)
        answer = self.answers.pop(0) if self.answers else None
        results = answer if isinstance(answer, list) else [answer]

        def reply():
            for result in results:
                if result is None:  # silence for a while
                    time.sleep(SILENCE_S)
                    continue
                time.sleep(0.03)
                self.client.handle_ack(mavlink.MAVLink_command_ack_message(msg.command, result))

        threading.Thread(target=reply, daemon=True).start()
        return True


def test_commands_retry_on_silence_and_stop_on_refusal():
    ok = _Autopilot([None, None, mavlink.MAV_RESULT_ACCEPTED])
    result = ok.client.run((1, 1), mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,))
    assert result.accepted and result.attempts == 3
    assert [m.confirmation for m in ok.sent] == [0, 1, 2]
    denied = _Autopilot([mavlink.MAV_RESULT_DENIED])
    result = denied.client.run((1, 1), mavlink.MAV_CMD_DO_SET_MODE, (1.0, 4.0))
    assert not result.accepted and result.attempts == 1 and "DENIED" in result.describe()
    silent = _Autopilot([])
    result = silent.client.run((1, 1), mavlink.MAV_CMD_DO_SET_MODE, (1.0, 4.0))
    assert result.result is None and result.attempts == 3


def test_in_progress_extends_the_wait():
    # IN_PROGRESS at ~0.53 s, the final ACK at ~1.06 s: past the 1.0 s timeout, in time only
    # because IN_PROGRESS restarted the wait (else the command would have been resent). The
    # margins are ~0.47 s either way, so a loaded machine's thread delays do not decide it.
    answers = [None, mavlink.MAV_RESULT_IN_PROGRESS, None, mavlink.MAV_RESULT_ACCEPTED]
    slow = _Autopilot([answers], timeout_s=1.0)
    result = slow.client.run((1, 1), mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, 0, 0, 0, 10.0))
    assert result.accepted and result.attempts == 1
