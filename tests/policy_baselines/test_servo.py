"""The classical visual-servo pursuit baseline on constructed windows.

Boxes are made by projecting a pedestrian-sized body through the simulator's camera model
(cosfly_sim.camera: 90 deg HFOV, fixed pitch), as the sim's truth boxes are.
"""

from __future__ import annotations

import math

import numpy as np
from cosfly_policy.interface import Window
from cosfly_policy.policies.servo import ServoPolicy, slant_range
from cosfly_sim.camera import DEFAULT_CAMERA, camera_axes
from cosfly_sim.limits import FRAME_DT, HISTORY_FRAMES, STANDOFF_M, STEP_DT

FRAMES = np.zeros((HISTORY_FRAMES, 360, 640, 3), np.uint8)  # the servo never reads pixels


def project_box(pose: np.ndarray, target_xy: np.ndarray) -> np.ndarray:
    """0-1000 grid box of a 0.5 x 0.5 x 1.75 m body standing at target_xy."""
    k = DEFAULT_CAMERA
    forward, right, up = camera_axes(float(pose[3]), k.pitch)
    corners = np.array(
        [[target_xy[0] + dx, target_xy[1] + dy, z]
         for dx in (-0.25, 0.25) for dy in (-0.25, 0.25) for z in (0.0, 1.75)]
    )  # fmt: skip
    rel = corners - pose[:3]
    depth = rel @ forward
    u = k.cx + k.fx * (rel @ right) / depth
    v = k.cy - k.fy * (rel @ up) / depth
    return np.array([u.min() / 640, v.min() / 360, u.max() / 640, v.max() / 360]) * 1000.0


def window_for(pose, target_at, stamp=10.0, step=0, visible=True, privileged=None) -> Window:
    """History boxes of a target whose position at time t is target_at(t)."""
    poses = np.tile(np.asarray(pose, float), (HISTORY_FRAMES, 1))
    times = [stamp - (HISTORY_FRAMES - 1 - i) * FRAME_DT for i in range(HISTORY_FRAMES)]
    boxes = np.stack([project_box(poses[i], target_at(t)) for i, t in enumerate(times[:-1])])
    vis = np.full(HISTORY_FRAMES - 1, visible)
    if not visible:
        boxes[:] = 0.0
    return Window(FRAMES, "follow the pedestrian", poses, boxes, vis, step, stamp, privileged)


def range_after(chunk: np.ndarray, pose: np.ndarray, target_xy: np.ndarray) -> float:
    end = np.asarray(pose, float) + chunk.sum(0)
    return math.hypot(math.hypot(*(target_xy - end[:2])), end[2] - 0.875)


def test_slant_range_inverts_the_projection():
    # A 1.75 m target 28 m away seen 12 m below: h = fy H cos(theta) / d.
    d, dz = 28.0, 12.0
    h = DEFAULT_CAMERA.fy * 1.75 * math.sqrt(d * d - dz * dz) / d / d
    assert abs(slant_range(h, dz, DEFAULT_CAMERA.fy, 1.75) - d) < 1e-6


def test_turns_towards_an_offset_box_and_closes_the_range():
    pose = np.array([0.0, 0.0, 14.0, 0.0])
    far_right = np.array([40.0 * math.cos(-0.3), 40.0 * math.sin(-0.3)])
    pred = ServoPolicy().predict(window_for(pose, lambda t: far_right))
    assert pred.chunk.shape == (8, 4) and pred.is_finite()
    assert pred.chunk[0, 3] < -0.05  # target right of centre: yaw clockwise
    assert pred.chunk[0, 0] > 1.0  # and fly towards it
    start = math.hypot(40.0, 14.0 - 0.875)
    assert abs(range_after(pred.chunk, pose, far_right) - STANDOFF_M) < abs(start - STANDOFF_M) / 2
    # The estimated target sits where the box says it is.
    assert np.linalg.norm(np.array(pred.extra["target_xy"]) - far_right) < 1.0

    near_left = np.array([14.0 * math.cos(0.25), 14.0 * math.sin(0.25)])
    pred = ServoPolicy().predict(window_for(pose, lambda t: near_left))
    assert pred.chunk[0, 3] > 0.02  # left of centre: counter-clockwise
    assert range_after(pred.chunk[:1], pose, near_left) > math.hypot(14.0, 13.125)  # backs off


def test_predicted_box_follows_the_target():
    pose = np.array([0.0, 0.0, 14.0, 0.0])
    walk = lambda t: np.array([24.0, 3.0]) + np.array([1.2, 0.5]) * (t - 8.0)  # noqa: E731
    pred = ServoPolicy().predict(window_for(pose, walk))
    truth = project_box(pose, walk(10.0))
    centre = lambda b: np.array([(b[0] + b[2]) / 2, (b[1] + b[3]) / 2])  # noqa: E731
    assert np.linalg.norm(centre(pred.box) - centre(truth)) < 10.0  # grid units
    assert pred.visibility == 1.0


def test_extrapolates_at_constant_velocity_while_hidden():
    pose = np.array([0.0, 0.0, 14.0, 0.0])
    velocity = np.array([1.2, 0.4])
    walk = lambda t: np.array([26.0, 2.0]) + velocity * (t - 10.0)  # noqa: E731
    servo = ServoPolicy()
    seen = servo.predict(window_for(pose, walk, stamp=10.0, step=0))
    np.testing.assert_allclose(servo.track.vel, velocity, atol=0.15)

    moved = pose + seen.chunk[0]
    hidden = servo.predict(window_for(moved, walk, stamp=10.0 + STEP_DT, step=1, visible=False))
    assert "hold" not in hidden.extra and hidden.visibility == 0.0
    assert hidden.extra["hidden_for_s"] > STEP_DT
    # Dead reckoning puts the target where it really walked to.
    assert np.linalg.norm(np.array(hidden.extra["target_xy"]) - walk(10.0 + STEP_DT)) < 1.0
    # ... and the pursuit keeps moving with it rather than stopping.
    motion = hidden.chunk[:, :2].sum(0)
    assert motion @ velocity > 0.5 * np.linalg.norm(motion) * np.linalg.norm(velocity)

    # A second hidden decision keeps extrapolating from the same last-seen motion.
    moved = moved + hidden.chunk[0]
    later = servo.predict(window_for(moved, walk, stamp=10.0 + 2 * STEP_DT, step=2, visible=False))
    assert np.linalg.norm(np.array(later.extra["target_xy"]) - walk(10.0 + 2 * STEP_DT)) < 1.5


def test_never_seen_target_is_a_hold():
    pose = np.array([0.0, 0.0, 14.0, 0.0])
    pred = ServoPolicy().predict(window_for(pose, lambda t: np.zeros(2), visible=False))
    assert pred.visibility == 0.0 and "hold" in pred.extra
    np.testing.assert_array_equal(pred.chunk, np.zeros((8, 4)))


class _Trap(dict):
    """Privileged state that fails the test if anything reads it."""

    def __getitem__(self, key):
        raise AssertionError(f"servo read privileged[{key!r}]")

    def get(self, key, default=None):
        raise AssertionError(f"servo read privileged.get({key!r})")

    def __contains__(self, key):
        raise AssertionError(f"servo probed privileged for {key!r}")


def test_uses_no_privileged_state_and_is_deterministic():
    pose = np.array([5.0, -3.0, 12.0, 0.7])
    target = lambda t: np.array([5.0 + 25.0 * math.cos(0.8), -3.0 + 25.0 * math.sin(0.8)])  # noqa: E731
    a = ServoPolicy().predict(window_for(pose, target, privileged=_Trap(expert_chunk=1)))
    b = ServoPolicy().predict(window_for(pose, target))
    np.testing.assert_array_equal(a.chunk, b.chunk)
    np.testing.assert_array_equal(a.box, b.box)


def test_skipped_decisions_keep_the_track_and_new_episodes_drop_it():
    pose = np.array([0.0, 0.0, 14.0, 0.0])
    velocity = np.array([1.0, -0.5])
    walk = lambda t: np.array([26.0, 2.0]) + velocity * (t - 10.0)  # noqa: E731
    servo = ServoPolicy()
    servo.predict(window_for(pose, walk, stamp=10.0, step=0))
    # Step 1 was held by the tracker (never reached the policy); step 2 is hidden.
    later = servo.predict(window_for(pose, walk, stamp=10.0 + 2 * STEP_DT, step=2, visible=False))
    assert "hold" not in later.extra
    assert np.linalg.norm(np.array(later.extra["target_xy"]) - walk(10.0 + 2 * STEP_DT)) < 1.5
    # Step numbers restart: a new episode, and the old target must not leak into it.
    fresh = servo.predict(window_for(pose, walk, stamp=2.0, step=0, visible=False))
    assert "hold" in fresh.extra


def test_a_repeated_box_is_one_measurement():
    """Predicted history repeats the tracker's last box for every previous frame while the
    UAV moves; back-projected with each frame's pose it would smear into a fake velocity."""
    pose = np.array([0.0, 0.0, 12.8, 0.0])
    w = window_for(pose, lambda t: np.array([25.0, 0.0]))
    moving = np.array([pose + [1.5 * i, 0.0, 0.0, 0.0] for i in range(HISTORY_FRAMES)])
    repeated = Window(frames=w.frames, prompt=w.prompt, poses=moving,
                      boxes=np.tile(w.boxes[0], (HISTORY_FRAMES - 1, 1)), visible=w.visible,
                      step=w.step, stamp=w.stamp)  # fmt: skip
    seen = ServoPolicy().observe(repeated)
    assert len(seen) == 1
    assert seen[0][0] == repeated.stamp - (HISTORY_FRAMES - 1) * FRAME_DT  # the oldest frame
    # Distinct boxes (a walking target) are all used.
    walking = window_for(pose, lambda t: np.array([25.0, 1.2 * t]))
    assert len(ServoPolicy().observe(walking)) == HISTORY_FRAMES - 1
