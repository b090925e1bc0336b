"""Trail pursuit: the prior flies behind the target along its trail, into corners."""

from __future__ import annotations

import math

import numpy as np
import pytest
from cosfly_policy.interface import Window
from cosfly_policy.policies.pursuit import PursuitConfig, PursuitPolicy, PursuitPrior
from cosfly_policy.policies.servo import ServoPolicy


def _box_for(pose, target_xy):
    """The servo's own camera model gives the box of a target at target_xy."""
    servo = ServoPolicy()
    from cosfly_policy.policies.servo import TargetTrack

    servo.track = TargetTrack(np.asarray(target_xy, float), np.zeros(2), 0.0, 0.875)
    return servo.predict_box(np.asarray(pose, float), np.asarray(target_xy, float))


def _window(step, poses, targets, visible=True):
    boxes = np.stack([_box_for(p, t) for p, t in zip(poses[:-1], targets[:-1], strict=True)])
    return Window(
        frames=np.zeros((5, 360, 640, 3), np.uint8),
        prompt="follow the pedestrian",
        poses=np.asarray(poses, float),
        boxes=boxes.astype(np.float32),
        visible=np.full(4, visible),
        step=step,
        stamp=2.0 + 2.5 * step,
    )


def test_holds_until_the_target_was_seen():
    pose = [0.0, 0.0, 12.8, 0.0]
    w = _window(0, [pose] * 5, [[25.0, 0.0]] * 5, visible=False)
    pred = PursuitPolicy().predict(w)
    assert np.all(pred.chunk == 0) and "hold" in pred.extra


def test_closes_in_on_a_far_target_and_waits_for_a_near_one():
    targets = [[25.0 + 0.65 * i, 0.0] for i in range(5)]
    far = PursuitPolicy().predict(_window(0, [[-20.0, 0.0, 12.8, 0.0]] * 5, targets))
    assert far.chunk[0, 0] > 2.0 and abs(far.chunk[0, 1]) < 0.5, far.chunk[0]
    # Closer than the stand-off (10.7 m back at 14 m slant): it never backs into space it
    # has not seen anyone walk through; it waits.
    near = PursuitPolicy().predict(_window(0, [[22.0, 0.0, 10.0, 0.0]] * 5, targets))
    assert np.abs(near.chunk[0, :2]).max() < 0.5, near.chunk[0]
    assert np.all(np.isfinite(near.chunk))


def test_goal_stops_at_the_corner_where_the_line_of_sight_leaves_the_trail():
    prior = PursuitPrior(PursuitConfig(corridor_m=2.0))
    trail = [np.array([x, 0.0]) for x in np.arange(-40.0, 0.5, 1.0)]
    trail += [np.array([0.0, y]) for y in np.arange(1.0, 10.5, 1.0)]
    target = np.array([0.0, 10.0])
    goal = prior.goal(target, trail[:-1], horiz=25.0)
    # Straight-line trail: the goal would be 25 m back; around the corner it stays near it.
    assert np.linalg.norm(goal - np.array([0.0, 0.0])) < 4.0
    straight = [np.array([x, 0.0]) for x in np.arange(-40.0, 0.5, 1.0)]
    far = prior.goal(np.array([0.0, 0.0]), straight[:-1], horiz=25.0)
    assert far[0] == pytest.approx(-25.0, abs=1.0)


def test_yaw_turns_towards_a_target_off_the_axis():
    pose = [0.0, 0.0, 12.8, 0.0]
    targets = [[20.0, 15.0 + 0.5 * i] for i in range(5)]
    pred = PursuitPolicy().predict(_window(0, [pose] * 5, targets))
    assert pred.chunk[0, 3] > math.radians(5)


def test_flight_offset_translates_the_flight_line_beside_the_trail():
    class BesidePrior(PursuitPrior):
        def flight_offset(self, window, target_xy, target_vel):
            return np.array([0.0, 4.0])  # 4 m to the left of a target walking along +x

    targets = [[25.0 + 0.65 * i, 0.0] for i in range(5)]
    poses = [[-20.0, 0.0, 12.8, 0.0]] * 5
    on_trail, beside = PursuitPolicy(), PursuitPolicy()
    beside.prior = BesidePrior()
    a = on_trail.predict(_window(0, poses, targets)).chunk
    b = beside.predict(_window(0, poses, targets)).chunk
    assert abs(a[:, 1].sum()) < 0.5  # straight down the trail
    # The same pursuit, flown along a line 4 m to the side (gain 0.8 per step gets there).
    assert b[:, 1].sum() == pytest.approx(4.0, abs=0.5)
    assert np.allclose(a[:, 0], b[:, 0], atol=0.6) and np.allclose(a[:, 2], b[:, 2])
