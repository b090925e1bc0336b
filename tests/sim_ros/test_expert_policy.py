"""ExpertPolicy: the privileged expert behind the one policy interface."""

from __future__ import annotations

import numpy as np
import pytest
from cosfly_policy.interface import Policy, Window
from cosfly_sim.expert_policy import ExpertPolicy


def window(privileged=None, boxes=None, visible=None) -> Window:
    return Window(
        frames=np.zeros((0, 360, 640, 3), np.uint8),
        prompt="Follow the pedestrian.",
        poses=np.zeros((0, 4)),
        boxes=np.zeros((0, 4)) if boxes is None else boxes,
        visible=np.zeros(0, bool) if visible is None else visible,
        privileged=privileged,
    )


def test_is_a_policy_and_refuses_without_privileged_state():
    policy = ExpertPolicy()
    assert isinstance(policy, Policy) and policy.name == "expert"
    with pytest.raises(ValueError, match="privileged"):
        policy.predict(window())
    with pytest.raises(ValueError, match="expert_chunk"):
        policy.predict(window({"expert_chunk": np.zeros((3, 4))}))


def test_falls_back_to_the_history_for_box_and_visibility():
    boxes = np.array([[0, 0, 0, 0], [100, 200, 110, 230]], np.float32)
    prediction = ExpertPolicy().predict(
        window({"expert_chunk": np.ones((8, 4))}, boxes=boxes, visible=np.array([False, True]))
    )
    np.testing.assert_array_equal(prediction.box, boxes[-1])
    assert prediction.visibility == 1.0 and prediction.chunk.shape == (8, 4)


def test_reads_a_live_env(short_suite):
    from cosfly_sim.env import TrackingEnv

    env = TrackingEnv(render=False)
    try:
        env.reset(short_suite.specs[0])
        prediction = ExpertPolicy().predict(window({"env": env}))
        np.testing.assert_allclose(prediction.chunk, env.expert_chunk(), atol=1e-6)
        assert prediction.is_finite()
    finally:
        env.close()
