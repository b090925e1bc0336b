"""The causal correction labeller (cosfly_sim/correction.py) on real episodes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from cosfly_sim.correction import ChunkCorrector, CorrectionConfig
from cosfly_sim.limits import FRAME_DT, STEP_DT, UAV_LIMITS


@pytest.fixture(scope="module")
def suburb_episode():
    from cosfly_sim.suites import load_suite

    return load_suite("unseen-test").get("unseen-test-0036")  # street trees over the sidewalk


def test_correction_shifts_only_the_first_steps_inside_the_limits_and_never_loses_score(
    suburb_episode,
):
    from cosfly_policy.policies.pursuit import PursuitPolicy
    from cosfly_policy.runner import ClosedLoopRunner

    runner = ClosedLoopRunner(render=False)
    try:
        run = runner.fly(PursuitPolicy(), suburb_episode, label=True, teacher="correction",
                         keep=True)  # fmt: skip
        env = runner.env
        corrector = ChunkCorrector(env.expert)
        moved = 0
        for d in run.decisions[:12]:
            prior, label = d.prediction.chunk.astype(np.float64), d.expert_chunk
            assert label.shape == prior.shape and np.all(np.isfinite(label))
            np.testing.assert_array_equal(label[2:], prior[2:])  # the ramp is two steps
            np.testing.assert_array_equal(label[:, 3], prior[:, 3])  # yaw is the prior's
            assert np.all(np.hypot(label[:, 0], label[:, 1]) <= UAV_LIMITS.max_step_xy + 1e-6)
            moved += int(not np.allclose(label, prior))
        assert moved > 0  # under the canopies it does move
        # On the live state: the chosen offset scores best, at least as well as no offset.
        pose, t = env.uav_pose, (env.frame_index - 1) * FRAME_DT
        chunk = run.decisions[-1].prediction.chunk.astype(np.float64)
        score = corrector.scores(chunk, pose, t)
        zero = int(np.flatnonzero((corrector.offsets == 0).all(1))[0])
        best = int(np.argmax(score))
        assert score[best] >= score[zero]
        out = corrector.correct(chunk, pose, t)
        if best == zero:
            np.testing.assert_array_equal(out, chunk)
    finally:
        runner.close()


def test_flying_the_correction_keeps_the_target_in_sight_where_the_prior_loses_it(
    suburb_episode,
):
    from cosfly_policy.policies.pursuit import PursuitPolicy
    from cosfly_policy.runner import ClosedLoopRunner

    runner = ClosedLoopRunner(render=False)
    try:
        prior = runner.fly(PursuitPolicy(), suburb_episode).metrics
        taught = runner.fly(PursuitPolicy(), suburb_episode, teacher="correction",
                            expert_prob=1.0, rng=np.random.default_rng(0)).metrics  # fmt: skip
    finally:
        runner.close()
    assert taught["tcr"] > prior["tcr"] + 0.3, (prior["tcr"], taught["tcr"])
    assert not taught["collision"]


def test_keeping_the_prior_path_leaves_only_the_moves_that_buy_line_of_sight(
    suburb_episode,
):
    from cosfly_policy.policies.pursuit import PursuitPolicy
    from cosfly_policy.runner import ClosedLoopRunner
    from cosfly_policy.training.relabel import decision_stamp

    variant = CorrectionConfig().with_overrides(["keep_prior_path=true"])
    runner = ClosedLoopRunner(render=False, correction=variant)
    try:
        run = runner.fly(PursuitPolicy(), suburb_episode, label=True, teacher="correction",
                         keep=True)  # fmt: skip
        env = runner.env
        default = ChunkCorrector(env.expert)
        others = np.arange(len(default.offsets)) != default.zero
        clearance_moves = 0
        for j, d in enumerate(run.decisions):
            prior = d.prediction.chunk.astype(np.float64)
            pose, stamp = d.window.poses[-1].astype(np.float64), decision_stamp(j)
            env.restore_scene(stamp, pose)
            # The runner's setting reached the teacher that labelled the flight.
            np.testing.assert_allclose(
                env.corrector.correct(prior, pose, stamp), d.expert_chunk, atol=1e-9
            )
            own, base = env.corrector.scores(prior, pose, stamp), default.scores(prior, pose, stamp)
            np.testing.assert_array_equal(own[others], base[others])  # only the prior's path
            assert np.isfinite(own[default.zero])
            best = int(np.argmax(own))
            assert best == default.zero or own[best] > own[default.zero]  # moves buy sight
            stays = np.allclose(d.expert_chunk, prior)
            clearance_moves += int(
                stays and not np.allclose(default.correct(prior, pose, stamp), prior)
            )
        assert clearance_moves > 0  # the default teacher moves off this unclear path, it stays
    finally:
        runner.close()


def test_an_unknown_teacher_is_refused(suburb_episode):
    from cosfly_policy.policies.pursuit import PursuitPolicy
    from cosfly_policy.runner import ClosedLoopRunner

    runner = ClosedLoopRunner(render=False)
    try:
        with pytest.raises(ValueError, match="teacher"):
            runner.fly(PursuitPolicy(), suburb_episode, label=True, teacher="oracle")
    finally:
        runner.close()


def test_teacher_overrides_parse_tuples_and_name_the_bad_field():
    cfg = CorrectionConfig().with_overrides(["step_weights=1,0.5", "keep_prior_path=yes"])
    assert cfg.step_weights == (1.0, 0.5) and cfg.keep_prior_path
    assert CorrectionConfig().step_weights == (1.0, 0.7, 0.5, 0.3)
    for bad in ("vertical_m=2,up", "keep_prior_path=maybe", "horizon=8"):
        with pytest.raises(ValueError, match=bad.split("=")[0]):
            CorrectionConfig().with_overrides([bad])
    with pytest.raises(ValueError, match="zero offset"):
        ChunkCorrector(None, CorrectionConfig(lateral_m=(-3.0, 3.0), keep_prior_path=True))


def test_the_teacher_variants_aim_at_the_target_see_its_true_route_and_its_view(
    suburb_episode,
):
    from cosfly_policy.policies.pursuit import PursuitPolicy
    from cosfly_policy.runner import ClosedLoopRunner
    from cosfly_policy.training.relabel import decision_stamp
    from cosfly_sim.expert import TARGET_Z
    from cosfly_sim.limits import STEP_DT, wrap_angle

    runner = ClosedLoopRunner(render=False)
    try:
        run = runner.fly(PursuitPolicy(), suburb_episode, keep=True)
        env, d = runner.env, run.decisions[10]
        pose, t = d.window.poses[-1].astype(np.float64), decision_stamp(10)
        prior = d.prediction.chunk.astype(np.float64)
        planner = env.expert
        # true_future: where the target will really be, not its straight-line forecast.
        future = ChunkCorrector(planner, CorrectionConfig(true_future=True)).target_forecast(t)
        for j, xy in enumerate(future, 1):
            np.testing.assert_allclose(xy, planner.target_xy(t + j * STEP_DT))
        # aim_yaw: each step faces the forecast target from where it ends, rate-limited.
        aimer = ChunkCorrector(planner, CorrectionConfig(aim_yaw=True))
        out = aimer.correct(prior, pose, t)
        np.testing.assert_array_equal(
            out[:, :3], ChunkCorrector(planner).correct(prior, pose, t)[:, :3]
        )
        ends = pose[:3] + np.cumsum(out[:, :3], axis=0)
        targets = aimer.target_forecast(t, len(out))
        yaw = pose[3] + np.cumsum(out[:, 3])
        most = UAV_LIMITS.max_step_yaw
        assert np.all(np.abs(out[:, 3]) <= most + 1e-9)
        free_steps = 0
        for j in range(len(out)):
            bearing = np.arctan2(*(targets[j] - ends[j, :2])[::-1])
            if abs(out[j, 3]) < most - 1e-9:  # not rate-limited: it faces the target
                assert abs(wrap_angle(bearing - yaw[j])) < 1e-6
                free_steps += 1
        assert free_steps > 0
        # in_view: straight above the target it is out of the tilted camera's view, and a
        # path there scores no line of sight where the plain teacher counts the free rays.
        tgt = planner.target_xy(t)
        standoff = 20.0
        good = np.array([tgt[0] - standoff, tgt[1], TARGET_Z + standoff * np.tan(planner.k.pitch)])
        above = np.array([tgt[0] + 0.5, tgt[1], 20.0])
        assert planner.off_vertical_view(good, tgt) == 0
        assert planner.off_vertical_view(above, tgt) > 10
        hover = np.zeros_like(prior)  # stay where we are
        over = np.r_[above, pose[3]]
        viewer = ChunkCorrector(planner, CorrectionConfig(in_view=True, keep_prior_path=True))
        plain = ChunkCorrector(planner, CorrectionConfig(keep_prior_path=True))
        env.restore_scene(t, over)
        zero = plain.zero
        assert viewer.scores(hover, over, t)[zero] < plain.scores(hover, over, t)[zero]
    finally:
        runner.close()


def replayed(run, env, every: int):
    """(pose, time, velocity, prior chunk) of every ``every``-th decision of a kept run, the
    scene put back as it was then."""
    from cosfly_policy.training.relabel import decision_stamp, window_velocity

    for row in range(0, len(run.decisions), every):
        d = run.decisions[row]
        pose, t = d.window.poses[-1].astype(np.float64), decision_stamp(row)
        env.restore_scene(t, pose)
        yield pose, t, window_velocity(d.window.poses), d.prediction.chunk.astype(np.float64)


def test_the_switch_teacher_takes_the_experts_chunk_only_where_it_sees_more_steps(
    suburb_episode,
):
    from cosfly_policy.policies.pursuit import PursuitPolicy
    from cosfly_policy.runner import ClosedLoopRunner
    from cosfly_policy.training.relabel import decision_stamp

    runner = ClosedLoopRunner(render=False)
    try:
        run = runner.fly(PursuitPolicy(), suburb_episode, keep=True)
        env = runner.env
        planner = env.expert
        plain = ChunkCorrector(planner)
        switch = ChunkCorrector(planner, CorrectionConfig(expert_switch_steps=1))
        assert not np.isfinite(CorrectionConfig().expert_switch_steps)  # off by default
        switched = kept = 0
        for pose, t, velocity, prior in replayed(run, env, every=3):
            shifted = plain.correct(prior, pose, t)
            expert = planner.plan(pose, t, len(prior), velocity)
            out = switch.correct(prior, pose, t, velocity)
            gain = switch.seen_steps(expert, pose, t) - switch.seen_steps(shifted, pose, t)
            if gain >= 1:
                np.testing.assert_array_equal(out, expert)
                switched += 1
            else:
                np.testing.assert_array_equal(out, shifted)
                kept += 1
            assert 0 <= switch.seen_steps(out, pose, t) <= len(out)
        assert switched > 0 and kept > 0
        # Turned away from the target, no step end sees it.
        pose, t = run.decisions[5].window.poses[-1].astype(np.float64), decision_stamp(5)
        env.restore_scene(t, pose)
        rel = planner.target_xy(t) - pose[:2]
        away = pose.copy()
        away[3] = np.arctan2(rel[1], rel[0]) + np.pi
        assert switch.seen_steps(np.zeros((8, 4)), away, t) == 0
    finally:
        runner.close()


def test_the_causal_switch_plans_and_counts_on_the_targets_forecast_walk(suburb_episode):
    from cosfly_policy.policies.pursuit import PursuitPolicy
    from cosfly_policy.runner import ClosedLoopRunner
    from cosfly_sim.expert import ForecastPlanner
    from cosfly_sim.forecast import polyline_points

    runner = ClosedLoopRunner(render=False)
    try:
        run = runner.fly(PursuitPolicy(), suburb_episode, keep=True)
        env = runner.env
        config = CorrectionConfig(expert_switch_steps=1, causal_switch=True)
        with pytest.raises(ValueError, match="need the map.s sidewalk graph"):
            ChunkCorrector(env.expert, config)
        plain = ChunkCorrector(env.expert)
        switch = ChunkCorrector(env.expert, config, graph=env.world.graph)
        judge = switch.judge
        assert isinstance(judge, ForecastPlanner) and judge is not env.expert
        hedged = ChunkCorrector(
            env.expert, replace(config, switch_corners=2), graph=env.world.graph
        )
        switched = kept = hedged_counts = 0
        for pose, t, velocity, prior in replayed(run, env, every=3):
            out = switch.correct(prior, pose, t, velocity)
            shifted = plain.correct(prior, pose, t)
            judge.observe(t)
            planned = judge.plan(pose, t, len(prior), velocity)
            seen = switch.seen_steps(shifted, pose, t, judge)
            if switch.seen_steps(planned, pose, t, judge) - seen >= 1:
                np.testing.assert_array_equal(out, planned)
                switched += 1
            else:
                np.testing.assert_array_equal(out, shifted)
                kept += 1
            # Over the branches the count is an expectation: between its walks' counts.
            now = env.expert.target_xy(t)
            walks = judge.forecast.walks(now, now - env.expert.target_xy(t - 1.0), 2)
            if walks:
                ahead = np.hypot(*(now - env.expert.target_xy(t - 1.0))) * STEP_DT * np.arange(1, 9)
                each = [
                    hedged.seen_mask(shifted, pose, polyline_points(w, ahead)).sum()
                    for _, w in walks
                ]
                assert min(each) - 1e-9 <= hedged.switch_count(shifted, pose, t) <= max(each) + 1e-9
                hedged_counts += 1
        assert switched > 0 and kept > 0 and hedged_counts > 0
    finally:
        runner.close()


def test_a_skipped_switch_plan_still_builds_the_experts_value_where_it_would_have(
    suburb_episode,
):
    """The expert's value sees the walkers where they are when it is built, so the switch,
    which skips plans that cannot gain, must still build it at the first decision."""
    from cosfly_policy.policies.pursuit import PursuitPolicy
    from cosfly_policy.runner import ClosedLoopRunner
    from cosfly_sim.expert import ExpertPlanner

    runner = ClosedLoopRunner(render=False)
    try:
        run = runner.fly(PursuitPolicy(), suburb_episode, keep=True)
        env, e = runner.env, runner.env.expert

        def fresh() -> ExpertPlanner:
            return ExpertPlanner(e.client, e.heightmap, e.target, (e.road_x, e.road_y), e.k,
                                 e.planned_frames)  # fmt: skip

        decisions = replayed(run, env, every=12)  # 0, then 12, each with its scene put back
        skipped, planned, late = fresh(), fresh(), fresh()
        pose, t, velocity, prior = next(decisions)
        never = ChunkCorrector(skipped, CorrectionConfig(expert_switch_steps=9))  # > 8 steps
        np.testing.assert_array_equal(never.correct(prior, pose, t, velocity),
                                      ChunkCorrector(e).correct(prior, pose, t))  # fmt: skip
        planned.plan(pose, t, 8, velocity)
        pose, t, velocity, _ = next(decisions)
        chunk = skipped.plan(pose, t, 8, velocity)
        np.testing.assert_array_equal(chunk, planned.plan(pose, t, 8, velocity))
        assert not np.allclose(chunk, late.plan(pose, t, 8, velocity), atol=1e-3)
    finally:
        runner.close()
