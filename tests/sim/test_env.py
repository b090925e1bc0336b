"""TrackingEnv: determinism, timing, bad input, collisions, the expert chunk."""

from __future__ import annotations

import numpy as np
import pytest
from cosfly_sim.env import TrackingEnv
from cosfly_sim.episode import EpisodeSpec
from cosfly_sim.generation import sample_spec
from cosfly_sim.limits import FRAME_DT, UAV_LIMITS
from cosfly_sim.world.layout import generate_layout


@pytest.fixture(scope="module")
def short_spec():
    env = TrackingEnv(render=False)
    try:
        return sample_spec(env, "test", "downtown", 0, 5, planned_frames=15)
    finally:
        env.close()


def run(spec: EpisodeSpec, render: bool):
    env = TrackingEnv(render=render)
    try:
        frames = env.reset(spec)
        while not env.done:
            frames += env.step(env.expert_chunk()[0]).frames
        return frames
    finally:
        env.close()


def test_same_spec_gives_bit_identical_frames_and_truth(short_spec):
    a, b = run(short_spec, True), run(short_spec, True)
    assert [f.frame for f in a] == list(range(15))
    assert [f.stamp for f in a] == [i * FRAME_DT for i in range(15)]
    for fa, fb in zip(a, b, strict=True):
        assert fa.image.shape == (360, 640, 3) and fa.image.dtype == np.uint8
        assert np.array_equal(fa.image, fb.image)
        assert np.array_equal(fa.uav_pose, fb.uav_pose)
        ta, tb = fa.truth, fb.truth
        assert (ta.visible, ta.in_view, ta.vis_frac, ta.distance) == (
            tb.visible,
            tb.in_view,
            tb.vis_frac,
            tb.distance,
        )
        assert np.array_equal(ta.bbox, tb.bbox) and np.array_equal(ta.target_pose, tb.target_pose)
        assert [(r.blocked, r.blocker_name) for r in ta.rays] == [
            (r.blocked, r.blocker_name) for r in tb.rays
        ]
    # The target walks and the image changes over the episode.
    assert not np.array_equal(a[0].image, a[-1].image)
    assert np.linalg.norm(a[-1].truth.target_pose[:2] - a[0].truth.target_pose[:2]) > 5.0


def test_layout_is_a_function_of_family_and_seed():
    a, b, c = (
        generate_layout("downtown", 3),
        generate_layout("downtown", 3),
        generate_layout("downtown", 4),
    )
    assert [(p.name, p.position, p.yaw) for p in a.props] == [
        (p.name, p.position, p.yaw) for p in b.props
    ]
    assert [p.position for p in a.props] != [p.position for p in c.props]
    kinds = {p.kind for p in a.props}
    assert {
        "building",
        "tree",
        "pole",
        "banner",
        "bus_shelter",
        "vehicle",
        "sidewalk",
        "road",
    } <= kinds


def test_preroll_hovers_and_steps_follow_the_timing(short_spec):
    env = TrackingEnv(render=False)
    try:
        frames = env.reset(short_spec)
        assert [f.frame for f in frames] == [0, 1, 2, 3, 4]
        assert all(np.array_equal(f.uav_pose, frames[0].uav_pose) for f in frames)
        assert frames[4].truth.target_pose[0] != frames[0].truth.target_pose[0] or (
            frames[4].truth.target_pose[1] != frames[0].truth.target_pose[1]
        )
        res = env.step(np.zeros(4))
        assert [f.frame for f in res.frames] == [5, 6, 7, 8, 9] and res.step == 1 and not res.done
        res = env.step(np.zeros(4))
        assert res.done and not res.collision and env.frame_index == 15
        with pytest.raises(RuntimeError):
            env.step(np.zeros(4))
    finally:
        env.close()


@pytest.mark.parametrize(
    "bad", [[np.nan, 0, 0, 0], [0, np.inf, 0, 0], [0, 0, -np.inf, 0], [0, 0, 0]]
)
def test_bad_step_input_raises(short_spec, bad):
    env = TrackingEnv(render=False)
    try:
        env.reset(short_spec)
        before = env.uav_pose.copy()
        with pytest.raises(ValueError):
            env.step(np.array(bad, dtype=np.float64))
        assert np.array_equal(env.uav_pose, before) and env.frame_index == 5  # nothing moved
    finally:
        env.close()


def test_collision_ends_the_episode(short_spec):
    layout = generate_layout("downtown", 0)
    building = next(p for p in layout.props if p.kind == "building" and p.parts[0].size[2] * 2 > 10)
    hx = building.parts[0].size[0]
    x, y, _ = building.position
    spec = EpisodeSpec(
        **{**short_spec.__dict__, "start_pose": (x - hx - 1.5, y, 5.0, 0.0), "episode_id": "crash"}
    )
    env = TrackingEnv(render=False)
    try:
        env.reset(spec)
        result = None
        for _ in range(3):
            result = env.step(np.array([5.0, 0.0, 0.0, 0.0]))
            if result.done:
                break
        assert result.collision and result.done and env.done
        assert result.collided_with == building.name
        assert len(result.frames) < 5
        with pytest.raises(RuntimeError):
            env.step(np.zeros(4))
    finally:
        env.close()


def test_expert_chunk_is_inside_the_limits(short_spec):
    env = TrackingEnv(render=False)
    try:
        env.reset(short_spec)
        chunk = env.expert_chunk()
        assert chunk.shape == (8, 4) and np.all(np.isfinite(chunk))
        assert np.all(np.hypot(chunk[:, 0], chunk[:, 1]) <= UAV_LIMITS.max_step_xy + 1e-9)
        assert np.all(np.abs(chunk[:, 2]) <= UAV_LIMITS.max_step_z + 1e-9)
        assert np.all(np.abs(chunk[:, 3]) <= UAV_LIMITS.max_step_yaw + 1e-9)
        assert np.array_equal(chunk, env.expert_chunk())  # deterministic
    finally:
        env.close()


def test_render_at_places_the_vehicle(short_spec):
    env = TrackingEnv(render=True)
    try:
        env.reset(short_spec)
        pose = np.array([*short_spec.start_pose])
        pose[2] += 3.0
        rec = env.render_at(pose, 3.5)
        assert rec.frame == 7 and rec.image.shape == (360, 640, 3)
        assert np.array_equal(rec.uav_pose, pose)
        with pytest.raises(ValueError):
            env.render_at(np.array([np.nan, 0, 0, 0]), 3.5)
        info = env.camera_info()
        assert (info.width, info.height) == (640, 360) and info.fx == pytest.approx(320.0)
    finally:
        env.close()


def test_topdown_render_writes_a_png(tmp_path):
    from cosfly_sim.topdown import render_topdown

    out = tmp_path / "map.png"
    layout = generate_layout("alleys", 1)
    render_topdown(layout, str(out), route=np.array([[0.0, 0.0], [20.0, 0.0]]), size_in=3.0)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
