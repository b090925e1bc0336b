"""The causal forecast (cosfly_sim/forecast.py) and the expert that plans on it
(ExpertPlanner's ForecastPlanner), on real maps and routes."""

from __future__ import annotations

import numpy as np
import pytest
from cosfly_sim.env import TrackingEnv
from cosfly_sim.expert import ExpertPlanner, ForecastPlanner
from cosfly_sim.forecast import SidewalkForecast, polyline_points
from cosfly_sim.suites import load_suite
from cosfly_sim.world.routes import RouteWalker


@pytest.fixture(scope="module")
def corner_env():
    """unseen-val-0003 (Easy): at 10 s the target walks east along a block side and turns
    north around the block's corner about a second later, where the prior loses it."""
    env = TrackingEnv(render=False)
    env.reset(load_suite("unseen-val").get("unseen-val-0003"))
    yield env
    env.close()


def test_the_forecast_turns_around_the_block_where_constant_velocity_walks_on(corner_env):
    expert = corner_env.expert
    forecast = SidewalkForecast(corner_env.world.graph)
    xy = expert.target_xy(10.0)
    vel = xy - expert.target_xy(9.0)
    ahead = np.array([5.0, 10.0, 20.0])
    truth = np.stack([expert.target_xy(10.0 + dt) for dt in ahead])
    predicted = forecast.track(xy, vel)(ahead)
    straight = xy[None, :] + vel[None, :] * ahead[:, None]
    np.testing.assert_allclose(predicted, truth, atol=0.05)
    assert np.linalg.norm(straight[-1] - truth[-1]) > 10.0
    # Standing still it stays; far off every walking line it goes on at constant velocity.
    np.testing.assert_allclose(forecast.track(xy, np.zeros(2))(ahead), np.tile(xy, (3, 1)))
    off = np.array([1e4, 1e4])
    np.testing.assert_allclose(forecast.track(off, vel)(ahead), off + vel * ahead[:, None])
    assert forecast.walk(off, vel) is None


def test_the_walks_through_the_next_corners_share_out_the_branch_probabilities(corner_env):
    expert = corner_env.expert
    forecast = SidewalkForecast(corner_env.world.graph)
    xy = expert.target_xy(10.0)
    vel = xy - expert.target_xy(9.0)
    for corners in (1, 2):
        walks = forecast.walks(xy, vel, corners)
        assert len(walks) >= 2**corners
        assert abs(sum(p for p, _ in walks) - 1.0) < 1e-9
        likeliest = max(walks, key=lambda w: w[0])[1]
        np.testing.assert_allclose(likeliest[: len(forecast.walk(xy, vel))], forecast.walk(xy, vel))
    # The target's own way on is one of them (it turns around the block at the corner).
    truth = np.stack([expert.target_xy(10.0 + dt) for dt in (5.0, 10.0)])
    ahead = [polyline_points(w, np.hypot(*vel) * np.array([5.0, 10.0])) for _, w in walks]
    assert min(np.abs(a - truth).max() for a in ahead) < 0.05
    assert forecast.walks(xy, np.zeros(2), 2) == []


def planner_for(env: TrackingEnv, walker: RouteWalker) -> ExpertPlanner:
    layout = env.world.layout
    return ExpertPlanner(
        env.client,
        env.world.scene.heightmap,
        walker,
        (layout.road_x, layout.road_y),
        env.intrinsics,
        planned_frames=env.spec.planned_frames,
    )


def test_the_forecast_planner_never_reads_the_targets_route_ahead(corner_env):
    """Two routes, equal up to past the decision and different after it: the privileged
    expert plans differently, the forecast planner exactly alike."""
    spec, t = corner_env.spec, 10.0
    truth = RouteWalker(spec.route, spec.target_speed, spec.stops)
    s_now, _ = truth.arc_length(t)
    cut = int(np.searchsorted(truth.cum, s_now + 2.0))  # the route's next point after now
    detour = [*spec.route[: cut + 1], (spec.route[cut][0] - 60.0, spec.route[cut][1] - 60.0)]
    other = RouteWalker(detour, spec.target_speed, spec.stops)
    np.testing.assert_allclose(other.pose(t)[:2], truth.pose(t)[:2])
    pose = corner_env.uav_pose
    forecast = SidewalkForecast(corner_env.world.graph)
    a, b = planner_for(corner_env, truth), planner_for(corner_env, other)
    assert not np.allclose(a.plan(pose, t, 8), b.plan(pose, t, 8), atol=1e-3)
    causal_a, causal_b = ForecastPlanner(a, forecast), ForecastPlanner(b, forecast)
    chunk = causal_a.plan(pose, t, 8)
    np.testing.assert_array_equal(chunk, causal_b.plan(pose, t, 8))
    assert chunk.shape == (8, 4) and np.all(np.isfinite(chunk))


def test_the_correction_teacher_scores_on_the_sidewalk_forecast_when_asked(corner_env):
    from cosfly_sim.correction import ChunkCorrector, CorrectionConfig
    from cosfly_sim.limits import STEP_DT

    expert, graph = corner_env.expert, corner_env.world.graph
    with pytest.raises(ValueError, match="sidewalk graph"):
        ChunkCorrector(expert, CorrectionConfig(sidewalk_forecast=True))
    walked = ChunkCorrector(expert, CorrectionConfig(sidewalk_forecast=True), graph=graph)
    straight = ChunkCorrector(expert, CorrectionConfig(), graph=graph)
    truth = np.stack([expert.target_xy(10.0 + j * STEP_DT) for j in range(1, 9)])
    np.testing.assert_allclose(walked.target_forecast(10.0, 8), truth, atol=0.05)
    assert np.linalg.norm(straight.target_forecast(10.0, 8)[-1] - truth[-1]) > 10.0
