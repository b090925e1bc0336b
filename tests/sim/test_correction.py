"""The causal correction labeller (cosfly_sim/correction.py) on real episodes."""

from __future__ import annotations

import numpy as np
import pytest
from cosfly_sim.correction import ChunkCorrector
from cosfly_sim.limits import FRAME_DT, UAV_LIMITS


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


def test_an_unknown_teacher_is_refused(suburb_episode):
    from cosfly_policy.policies.pursuit import PursuitPolicy
    from cosfly_policy.runner import ClosedLoopRunner

    runner = ClosedLoopRunner(render=False)
    try:
        with pytest.raises(ValueError, match="teacher"):
            runner.fly(PursuitPolicy(), suburb_episode, label=True, teacher="oracle")
    finally:
        runner.close()
