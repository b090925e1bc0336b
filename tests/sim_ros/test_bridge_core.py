"""BridgeCore without ROS, over the real TrackingEnv (rendering off): scheduling, commands."""

from __future__ import annotations

import math

import numpy as np
import pytest
from cosfly_sim.bridge_core import (
    ABORTED,
    DONE,
    RUNNING,
    BridgeConfig,
    BridgeCore,
    DecisionOut,
    FrameOut,
    StatusOut,
    Verdict,
    check_delta,
    to_ns,
)
from cosfly_sim.limits import FRAME_DT, UAV_LIMITS
from sim_ros_helpers import SHORT_FRAMES


@pytest.fixture(scope="module")
def env():
    from cosfly_sim.env import TrackingEnv

    return TrackingEnv(render=False)


class FakeClock:
    """A wall clock the test moves by hand, so pacing is checked without sleeping."""

    def __init__(self):
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def make_core(env, short_suite, clock=None, **overrides) -> BridgeCore:
    config = BridgeConfig(suite=str(short_suite.path), episode=short_suite.episode_ids[0])
    for key, value in overrides.items():
        setattr(config, key, value)
    core = BridgeCore(config, env=env, wall_clock=clock or FakeClock())
    assert core.plan_sequence() == []
    core.start()
    return core


def frames_of(events) -> list:
    return [e.record for e in events if isinstance(e, FrameOut)]


def statuses_of(events) -> list[StatusOut]:
    return [e for e in events if isinstance(e, StatusOut)]


def test_check_delta_limits():
    assert check_delta(np.zeros(4)) == ""
    assert check_delta(np.array([UAV_LIMITS.max_step_xy, 0, 0, 0])) == ""
    assert "horizontal" in check_delta(np.array([4.0, 4.0, 0, 0]))  # 5.66 m > 5 m
    assert "vertical" in check_delta(np.array([0, 0, -2.5, 0]))
    assert "yaw" in check_delta(np.array([0, 0, 0, math.radians(31)]))
    assert "non-finite" in check_delta(np.array([0, np.inf, 0, 0]))
    assert "shape" in check_delta(np.zeros(3))


def run_lockstep(core, answer):
    """Drive one lockstep episode; ``answer(decision) -> delta or None``. Returns events."""
    events = core.tick()
    while core.running:
        decision = core.expert_decision()
        delta = answer(decision)
        if delta is not None:
            core.on_command(to_ns(decision.stamp), delta)
        step_events = core.tick()
        assert step_events, "a command for the awaited decision must execute on the next tick"
        events += step_events
    return events


def test_lockstep_frames_statuses_and_stamps(env, short_suite):
    core = make_core(env, short_suite)
    events = run_lockstep(core, lambda d: d.chunk[0])
    records = frames_of(events)
    assert [r.frame for r in records] == list(range(SHORT_FRAMES))
    assert all(r.stamp == r.frame * FRAME_DT == r.truth.stamp for r in records)
    steps = SHORT_FRAMES // 5 - 1
    got = [(s.frame, s.step, s.state) for s in statuses_of(events)]
    expected = [(0, 0, RUNNING)] + [(5 * (k + 2), k + 1, RUNNING) for k in range(steps - 1)]
    assert got == expected + [(SHORT_FRAMES, steps, DONE)]
    # Decisions are offered at the newest frame of each step, in order.
    decisions = [(e.step, e.stamp) for e in events if isinstance(e, DecisionOut)]
    assert decisions == [(k, (5 * k + 4) * FRAME_DT) for k in range(steps)]


def test_bad_commands_hold_and_are_counted(env, short_suite):
    core = make_core(env, short_suite)
    pre_roll = frames_of(core.tick())
    hover = pre_roll[-1].uav_pose.copy()

    # NaN for the awaited decision: rejected, the step is flown as a hold.
    verdict, text = core.on_command(to_ns(2.0), np.array([1.0, np.nan, 0, 0]))
    assert verdict is Verdict.REJECTED and "non-finite" in text and "holding" in text
    assert core.on_command(to_ns(2.0), np.array([1.0, 0, 0, 0]))[0] is Verdict.DUPLICATE
    held = frames_of(core.tick())
    assert [r.frame for r in held] == [5, 6, 7, 8, 9]
    for record in held:
        np.testing.assert_allclose(record.uav_pose, hover, atol=1e-6)

    # A command for the step that just ran is stale; one for a later step is in the future.
    assert core.on_command(to_ns(2.0), np.zeros(4))[0] is Verdict.STALE
    assert core.on_command(to_ns(2.0) - 1, np.zeros(4))[0] is Verdict.STALE
    assert core.on_command(to_ns(7.0), np.zeros(4))[0] is Verdict.FUTURE
    assert core.tick() == []  # still waiting for step 1

    # Out of limits: rejected, hold.
    verdict, text = core.on_command(to_ns(4.5), np.array([50.0, 0, 0, 0]))
    assert verdict is Verdict.REJECTED and "horizontal" in text
    for record in frames_of(core.tick()):
        np.testing.assert_allclose(record.uav_pose, hover, atol=1e-6)

    # A valid command moves the UAV.
    assert core.on_command(to_ns(7.0), np.array([2.0, 0, 0, 0]))[0] is Verdict.ACCEPTED
    moved = frames_of(core.tick())
    assert moved[-1].uav_pose[0] - hover[0] > 0.5
    c = core.counters
    assert (c.accepted, c.rejected, c.stale, c.future, c.duplicate, c.held) == (1, 2, 2, 1, 1, 2)


def test_free_running_paces_frames_by_sim_time_and_holds_without_commands(env, short_suite):
    clock = FakeClock()
    core = make_core(env, short_suite, clock=clock, mode="free", realtime_factor=2.0)
    released = []  # (frame, wall time it came out)
    statuses = []
    while core.running or not core.finished:
        for event in core.tick():
            if isinstance(event, FrameOut):
                released.append((event.record.frame, clock.now, event.record.uav_pose))
            elif isinstance(event, StatusOut):
                statuses.append(event)
        clock.now += 0.01
        assert clock.now < 60, "free-running episode did not finish"
    assert [f for f, _, _ in released] == list(range(SHORT_FRAMES))
    # Frame f is due at sim time f * 0.5 s = wall f * 0.25 s at 2x (rendering takes no fake
    # wall time here), released on the first 10 ms tick at or after that.
    for frame, wall, _ in released:
        assert frame * 0.25 - 1e-9 <= wall <= frame * 0.25 + 0.011
    start = released[0][2]
    for _, _, pose in released:
        np.testing.assert_allclose(pose, start, atol=1e-6)
    assert core.counters.held == SHORT_FRAMES // 5 - 1
    assert statuses[-1].state == DONE


def test_free_running_late_command_is_stale(env, short_suite):
    clock = FakeClock()
    core = make_core(env, short_suite, clock=clock, mode="free", realtime_factor=1.0)
    while not any(isinstance(e, DecisionOut) for e in core.tick()):
        clock.now += 0.01
    # The deadline for decision 0 (t=2.0 s) is the next frame (t=2.5 s): 0.5 s wall at 1x.
    clock.now += 0.6
    core.tick()
    verdict, _ = core.on_command(to_ns(2.0), np.array([1.0, 0, 0, 0]))
    assert verdict is Verdict.STALE
    assert core.counters.held == 1


def test_reset_unknown_episode_and_abort(env, short_suite):
    core = make_core(env, short_suite)
    core.tick()
    ok, message, _ = core.request_reset("", "no-such-episode", 0)
    assert not ok and "no-such-episode" in message
    assert core.running  # the running episode is untouched
    ok, message, episode_id = core.request_reset("", short_suite.episode_ids[1], 0)
    assert ok and episode_id == short_suite.episode_ids[1]
    events = core.tick()
    status = statuses_of(events)
    assert (status[0].state, status[0].spec.episode_id) == (ABORTED, short_suite.episode_ids[0])
    assert (status[1].state, status[1].spec.episode_id) == (RUNNING, short_suite.episode_ids[1])
    ok, _, episode_id = core.request_reset("", "", 3)  # by seed: 3 % 2 episodes -> the second
    assert ok and episode_id == short_suite.episode_ids[1]


def test_sequence_of_episodes_runs_in_order(env, short_suite):
    core = make_core(env, short_suite, episodes=2)
    assert [s.episode_id for s in core.queue] == short_suite.episode_ids
    run_lockstep(core, lambda d: np.zeros(4))
    assert core.tick()  # the next episode starts on the following tick
    run_lockstep(core, lambda d: np.zeros(4))
    assert [outcome for _, outcome in core.finished] == ["DONE", "DONE"]


def test_invalid_suite_file_names_episode_and_field(env, short_suite, tmp_path):
    from sim_ros_helpers import write_broken_suite

    path = write_broken_suite(tmp_path / "broken.json", short_suite.specs[0])
    core = BridgeCore(BridgeConfig(suite=str(path)), env=env)
    problems = core.plan_sequence()
    assert problems and any(
        short_suite.specs[0].episode_id in p and "target_speed" in p for p in problems
    ), problems
    ok, message, _ = core.request_reset(str(path), short_suite.specs[0].episode_id, 0)
    assert not ok and "target_speed" in message


def test_lockstep_timeout_holds_when_no_command_comes(env, short_suite):
    clock = FakeClock()
    core = make_core(env, short_suite, clock=clock, lockstep_timeout_s=1.0)
    hover = frames_of(core.tick())[-1].uav_pose
    clock.now += 0.9
    assert core.tick() == []  # still waiting
    clock.now += 0.2
    held = frames_of(core.tick())
    assert [r.frame for r in held] == [5, 6, 7, 8, 9]
    assert np.abs(held[-1].uav_pose - hover).max() < 1e-6
    assert core.counters.held == 1
