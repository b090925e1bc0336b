"""The kinematic-feasibility clamp and the receding-horizon controller."""

from __future__ import annotations

import math

import numpy as np
import pytest
from cosfly_policy.clamp import check_feasible, clamp_chunk
from cosfly_policy.controller import RecedingHorizonController
from cosfly_sim.limits import ACTION_HORIZON, STEP_DT, UAV_LIMITS

L = UAV_LIMITS
MAX_XY, MAX_Z, MAX_YAW = L.max_speed_xy * STEP_DT, L.max_speed_z * STEP_DT, L.max_yaw_rate * STEP_DT
MAX_DXY, MAX_DZ = L.max_accel_xy * STEP_DT**2, L.max_accel_z * STEP_DT**2
TOL = 1e-9


def _assert_within_limits(chunk: np.ndarray, prev: np.ndarray) -> None:
    """The bounds written out independently of the clamp's own checker."""
    last = prev
    for d in chunk:
        assert math.hypot(d[0], d[1]) <= MAX_XY + TOL
        assert abs(d[2]) <= MAX_Z + TOL
        assert abs(d[3]) <= MAX_YAW + TOL
        assert math.hypot(d[0] - last[0], d[1] - last[1]) <= MAX_DXY + TOL
        assert abs(d[2] - last[2]) <= MAX_DZ + TOL
        last = d


def _random_feasible_prev(rng: np.random.Generator) -> np.ndarray:
    angle, speed = rng.uniform(-math.pi, math.pi), rng.uniform(0, MAX_XY)
    return np.array(
        [speed * math.cos(angle), speed * math.sin(angle), rng.uniform(-MAX_Z, MAX_Z), 0.0]
    )


def test_random_chunks_respect_every_limit():
    rng = np.random.default_rng(1234)
    scale = np.array([MAX_XY, MAX_XY, MAX_Z, MAX_YAW])
    for _ in range(400):
        chunk = rng.normal(size=(ACTION_HORIZON, 4)) * scale * rng.uniform(0.1, 4.0)
        prev = _random_feasible_prev(rng)
        out = clamp_chunk(chunk, prev)
        assert out.chunk.shape == (ACTION_HORIZON, 4) and not out.nonfinite
        _assert_within_limits(out.chunk, prev)
        assert check_feasible(out.chunk, prev) == []


def test_feasible_chunk_passes_unchanged():
    chunk = np.tile([1.0, -0.5, 0.2, 0.05], (ACTION_HORIZON, 1))
    out = clamp_chunk(chunk, np.array([1.0, -0.5, 0.2, 0.0]))
    assert not out.clamped
    np.testing.assert_allclose(out.chunk, chunk)


def test_speed_limit_keeps_direction():
    out = clamp_chunk(np.array([[30.0, 40.0, 0.0, 0.0]]), np.array([3.0, 4.0, 0.0, 0.0]))
    np.testing.assert_allclose(out.chunk[0, :2], [0.6 * MAX_XY, 0.8 * MAX_XY])
    assert out.clamped


def test_acceleration_limited_from_the_executed_delta():
    # Flying forward at full speed, the chunk asks for full speed backwards at once.
    prev = np.array([MAX_XY, 0.0, MAX_Z, 0.0])
    out = clamp_chunk(np.tile([-MAX_XY, 0.0, -MAX_Z, 0.0], (3, 1)), prev)
    np.testing.assert_allclose(out.chunk[0, :3], [MAX_XY - MAX_DXY, 0.0, MAX_Z - MAX_DZ])
    # The next step continues from the clamped first one, not from the request.
    np.testing.assert_allclose(out.chunk[1, 0], max(-MAX_XY, MAX_XY - 2 * MAX_DXY))
    np.testing.assert_allclose(out.chunk[1, 2], max(-MAX_Z, MAX_Z - 2 * MAX_DZ))
    _assert_within_limits(out.chunk, prev)
    # The same request from rest is not limited by acceleration on the first step.
    rest = clamp_chunk(np.tile([-MAX_XY, 0.0, -MAX_Z, 0.0], (3, 1)))
    np.testing.assert_allclose(rest.chunk[0, :3], [-MAX_XY, 0.0, -MAX_Z])


def test_yaw_is_wrapped_then_rate_limited():
    out = clamp_chunk(np.array([[0, 0, 0, 2 * math.pi - 0.05], [0, 0, 0, 3.0]]))
    np.testing.assert_allclose(out.chunk[:, 3], [-0.05, MAX_YAW])


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_chunk_becomes_a_flagged_hold(bad):
    chunk = np.ones((ACTION_HORIZON, 4))
    chunk[3, 1] = bad
    out = clamp_chunk(chunk, np.array([1.0, 0.0, 0.0, 0.0]))
    assert out.nonfinite and out.clamped
    np.testing.assert_array_equal(out.chunk, np.zeros((ACTION_HORIZON, 4)))


def test_wrong_shape_is_a_clear_error():
    with pytest.raises(ValueError, match="chunk"):
        clamp_chunk(np.zeros((8, 3)))


def test_controller_executes_only_the_first_clamped_delta():
    ctrl = RecedingHorizonController()
    chunk = np.zeros((ACTION_HORIZON, 4))
    chunk[0] = [2.0, 1.0, 0.5, 0.1]
    chunk[1:] = [4.0, 0.0, 0.0, 0.0]  # never executed this step
    step = ctrl.step(chunk)
    np.testing.assert_allclose(step.executed, [2.0, 1.0, 0.5, 0.1])
    assert step.chunk.shape == (ACTION_HORIZON, 4) and not step.hold
    np.testing.assert_allclose(ctrl.last_executed, step.executed)


def test_controller_limits_acceleration_across_decisions_and_resets():
    ctrl = RecedingHorizonController()
    ctrl.step(np.tile([MAX_XY, 0.0, 0.0, 0.0], (ACTION_HORIZON, 1)))
    reverse = np.tile([-MAX_XY, 0.0, 0.0, 0.0], (ACTION_HORIZON, 1))
    np.testing.assert_allclose(ctrl.step(reverse).executed[0], MAX_XY - MAX_DXY)
    ctrl.reset()  # a new episode starts at rest: no limit from the old motion
    np.testing.assert_allclose(ctrl.step(reverse).executed[0], -MAX_XY)


def test_controller_holds_on_non_finite_chunks():
    ctrl = RecedingHorizonController()
    ctrl.step(np.tile([1.0, 0.0, 0.0, 0.0], (ACTION_HORIZON, 1)))
    step = ctrl.step(np.full((ACTION_HORIZON, 4), math.nan))
    assert step.hold
    np.testing.assert_array_equal(step.executed, np.zeros(4))
    assert ctrl.hold().hold
