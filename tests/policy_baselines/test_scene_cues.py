"""Scene cues: the prior reads the road side and the block-side skyline off the frame."""

from __future__ import annotations

import numpy as np
import pytest
from cosfly_policy.policies import scene_cues
from cosfly_policy.policies.pursuit import PursuitConfig, PursuitPrior
from cosfly_sim.camera import DEFAULT_CAMERA, Camera
from test_pursuit import _window

SKY = (120, 168, 222)
ASPHALT = (77, 77, 82)
GRASS = (87, 128, 71)


def test_ground_points_invert_the_camera_projection():
    pose = np.array([3.0, -2.0, 11.0, 0.6])
    mask = np.zeros((DEFAULT_CAMERA.height // 4, DEFAULT_CAMERA.width // 4), bool)
    mask[40::7, ::9] = True  # rows below the horizon
    xy = scene_cues.ground_points(mask, pose)
    assert len(xy) == mask.sum()
    pixels, depth = Camera(0).project(pose, np.c_[xy, np.zeros(len(xy))])
    rows, cols = np.nonzero(mask)
    expected = np.c_[cols * 4 + 2, rows * 4 + 2]
    np.testing.assert_allclose(pixels, expected, atol=1e-6)
    assert np.all(depth > 0)


def _street_frame(pose, road_left: bool, sky_left: bool, sky_right: bool) -> np.ndarray:
    """A frame of a street along +x at y = 0: asphalt on one side of the walking line,
    grass on the other, sky painted over the top band of the chosen halves."""
    h, w = DEFAULT_CAMERA.height, DEFAULT_CAMERA.width
    image = np.zeros((h, w, 3), np.uint8)
    everything = np.ones((h // 4, w // 4), bool)
    everything[: h // 8] = False  # the top rows are sky or facade, not ground
    rows, cols = np.nonzero(everything)
    xy = scene_cues.ground_points(everything, pose)
    on_road = xy[:, 1] > 1.5 if road_left else xy[:, 1] < -1.5
    colours = np.where(on_road[:, None], ASPHALT, GRASS).astype(np.uint8)
    for (r, c), colour in zip(zip(rows, cols, strict=True), colours, strict=True):
        image[r * 4 : r * 4 + 4, c * 4 : c * 4 + 4] = colour
    band = int(h * 0.25)
    if sky_left:
        image[:band, : w // 2] = SKY
    if sky_right:
        image[:band, w // 2 :] = SKY
    return image


def _street_windows(road_left: bool, sky_left: bool, sky_right: bool, steps: int = 2):
    """Consecutive decisions' windows over the same street (the cues are smoothed)."""
    windows = []
    for step in range(steps):
        targets = [[25.0 + 2.5 * step + 0.65 * i, 0.0] for i in range(5)]
        poses = [[10.0 + 2.5 * step, 0.0, 10.0, 0.0]] * 5
        window = _window(step, poses, targets)
        window.frames[-1] = _street_frame(np.asarray(poses[-1]), road_left, sky_left, sky_right)
        windows.append(window)
    return windows


def _fly(prior: PursuitPrior, windows) -> np.ndarray:
    for window in windows:
        prior.update(window)
    return prior.chunk(windows[-1])


def test_road_side_reads_where_the_asphalt_lies():
    pose = np.array([10.0, 0.0, 10.0, 0.0])
    for road_left, sign in ((True, 1.0), (False, -1.0)):
        image = _street_frame(pose, road_left, True, True)
        score, count = scene_cues.road_side(image, pose, np.array([27.0, 0.0]), np.array([1.0, 0]))
        assert score == pytest.approx(sign) and count > 100
    # Walking the other way swaps the sides.
    score, _ = scene_cues.road_side(image, pose, np.array([27.0, 0.0]), np.array([-1.0, 0]))
    assert score == pytest.approx(1.0)


def test_the_scene_reading_names_the_open_side_in_the_uav_frame():
    pose, target = np.array([10.0, 0.0, 10.0, 0.0]), np.array([27.0, 0.0])
    names = scene_cues.SCENE_FEATURES
    # Road right of the walking line, sky over the left half: the block side is open, left.
    image = _street_frame(pose, road_left=False, sky_left=True, sky_right=False)
    reading = dict(zip(names, scene_cues.scene_reading(image, pose, target, np.array([1.0, 0])),
                       strict=True))  # fmt: skip
    assert reading["road_side"] == pytest.approx(-1.0) and reading["road_pixels"] > 0.5
    assert reading["sky_left"] > 0.5 and reading["sky_right"] == 0.0
    assert reading["block_left"] == 1.0 and reading["open_left"] == 1.0
    assert reading["block_sky"] == pytest.approx(reading["sky_left"])
    # Facing against the walk, the block side is on the image's right; its half has no sky.
    turned = np.array([40.0, 0.0, 10.0, np.pi])
    image = _street_frame(turned, road_left=False, sky_left=True, sky_right=False)
    reading = dict(zip(names, scene_cues.scene_reading(image, turned, target, np.array([1.0, 0])),
                       strict=True))  # fmt: skip
    assert reading["block_left"] == -1.0 and reading["open_left"] == 0.0
    # A black frame (pixel-free runs) reads nothing.
    black = np.zeros_like(image)
    assert not scene_cues.scene_reading(black, pose, target, np.array([1.0, 0])).any()


def test_black_frames_leave_the_prior_as_it_was():
    targets = [[25.0 + 0.65 * i, 0.0] for i in range(5)]
    window = _window(0, [[10.0, 0.0, 10.0, 0.0]] * 5, targets)
    with_cues, without = PursuitPrior(), PursuitPrior(PursuitConfig(open_streets=False))
    for prior in (with_cues, without):
        prior.update(window)
    assert not with_cues.open_street and with_cues.block_side == 0.0
    np.testing.assert_array_equal(with_cues.chunk(window), without.chunk(window))


def test_an_open_block_side_moves_the_flight_line_over_it_and_up():
    windows = _street_windows(road_left=False, sky_left=True, sky_right=False)
    first = PursuitPrior()
    first.update(windows[0])
    assert first.block_side == 1.0 and not first.open_street  # one reading is not settled
    base = _fly(PursuitPrior(PursuitConfig(open_streets=False)), windows)
    prior = PursuitPrior()
    chunk = _fly(prior, windows)
    assert prior.block_side == 1.0 and prior.open_street
    assert chunk[:, 1].sum() > base[:, 1].sum() + 1.0  # towards +y: the block on the left
    assert chunk[:, 2].sum() > base[:, 2].sum() + 1.0  # climbing to the open street's height
    assert np.all(np.isfinite(chunk))


def test_a_tall_block_side_keeps_the_prior_over_the_walking_line():
    # Sky only over the road side: the facades on the block side are tall.
    windows = _street_windows(road_left=False, sky_left=False, sky_right=True, steps=3)
    prior = PursuitPrior()
    chunk = _fly(prior, windows)
    assert prior.block_side == 1.0 and not prior.open_street
    plain = _fly(PursuitPrior(PursuitConfig(open_streets=False)), windows)
    np.testing.assert_array_equal(chunk, plain)


@pytest.mark.parametrize(
    ("suite", "family", "is_open"), [("unseen-val", "suburb", True), ("train", "downtown", False)]
)
def test_cues_on_rendered_frames_agree_with_the_map(suite, family, is_open):
    from cosfly_sim.env import TrackingEnv
    from cosfly_sim.suites import load_suite

    spec = next(s for s in load_suite(suite).episodes if s.map_family == family)
    env = TrackingEnv(render=True)
    try:
        frame = env.reset(spec)[-1]
        layout = env.world.layout
    finally:
        env.close()
    route = np.asarray(spec.route)
    direction = (route[1] - route[0]) / np.linalg.norm(route[1] - route[0])
    left = np.array([-direction[1], direction[0]])
    target = np.asarray(frame.truth.target_pose[:2])

    def on_block(xy):
        return any(b.x0 <= xy[0] <= b.x1 and b.y0 <= xy[1] <= b.y1 for b in layout.blocks.values())

    probe = 1.0 + layout.walk_offset
    road_on_left = not on_block(target + probe * left)
    assert road_on_left == on_block(target - probe * left)  # the kerb is on one side only
    score, count = scene_cues.road_side(frame.image, frame.uav_pose, target, direction)
    assert count >= 20 and (score > 0.3 if road_on_left else score < -0.3), (score, count)
    # Above the horizon on the block side: sky over low houses, facades downtown.
    block_half = (-1.0 if road_on_left else 1.0) * scene_cues.image_side(frame.uav_pose, direction)
    assert block_half != 0.0
    left, right = scene_cues.skyline_openness(frame.image)
    sky = left if block_half > 0 else right
    assert (sky > 0.5) if is_open else (sky < 0.3), sky


def test_the_scene_teacher_labels_what_the_open_street_prior_flies_on_the_same_frames():
    """DAgger's "scene" teacher: the student flies without open streets, every label is
    the default prior's chunk on the student's own windows, and on a suburb street (open
    from the second decision) the labels leave the student's line."""
    import dataclasses

    from cosfly_policy.policies.pursuit import PursuitPolicy
    from cosfly_policy.runner import ClosedLoopRunner
    from cosfly_sim.suites import load_suite

    full = load_suite("unseen-val").get("unseen-val-0024")
    spec = dataclasses.replace(full, planned_frames=25, expert_path=full.expert_path[:25])
    runner = ClosedLoopRunner(render=True)
    try:
        run = runner.fly(PursuitPolicy(PursuitConfig(open_streets=False)), spec, label=True,
                         teacher="scene", keep=True)  # fmt: skip
    finally:
        runner.close()
    assert len(run.decisions) >= 4
    replay = PursuitPolicy()
    moved = 0
    for d in run.decisions:
        np.testing.assert_array_equal(d.expert_chunk, replay.predict(d.window).chunk)
        lateral = np.abs(d.expert_chunk[:, :2].sum(0) - d.prediction.chunk[:, :2].sum(0))
        moved += int(lateral.max() > 1.0)
    assert replay.prior.open_street and moved >= 2


def test_prior_overrides_parse_or_name_the_bad_field():
    from cosfly_policy.training.dagger import DaggerConfig

    cfg = PursuitConfig().with_overrides(["open_streets=false", "standoff_m=16"])
    assert cfg.open_streets is False and cfg.standoff_m == 16.0 and PursuitConfig().open_streets
    assert DaggerConfig(prior_overrides="open_streets=no, gain=0.6").prior_config().gain == 0.6
    for bad in ("standof_m=3", "open_streets=maybe", "gain=fast", "gain"):
        with pytest.raises(ValueError, match=bad.split("=")[0]):
            PursuitConfig().with_overrides([bad])
