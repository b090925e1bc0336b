"""UAV dynamics: every substep obeys limits.UAV_LIMITS, whatever is commanded."""

from __future__ import annotations

import math

import numpy as np
from cosfly_sim.limits import STEP_DT, UAV_LIMITS, wrap_angle
from cosfly_sim.uav import SUBSTEP_DT, WaypointFollower, clamp_delta, simulate_steps

EPS = 1e-9


def fly(deltas, start=(0.0, 0.0, 10.0, 0.0)):
    f = WaypointFollower()
    f.reset(np.array(start))
    states = [f.state.pose()]
    vels = [f.state.velocity.copy()]
    for d in deltas:
        f.command(np.asarray(d, dtype=np.float64))
        for _ in range(int(round(STEP_DT / SUBSTEP_DT))):
            s = f.substep()
            states.append(s.pose())
            vels.append(s.velocity.copy())
    return np.array(states), np.array(vels)


def test_limits_hold_for_wild_commands():
    rng = np.random.default_rng(0)
    deltas = rng.normal(0, 8, size=(40, 4))  # far beyond the per-step envelope
    deltas[::7] *= 0  # and some holds
    poses, vels = fly(deltas)
    lim = UAV_LIMITS
    speed_xy = np.hypot(vels[:, 0], vels[:, 1])
    assert speed_xy.max() <= lim.max_speed_xy + EPS
    assert np.abs(vels[:, 2]).max() <= lim.max_speed_z + EPS
    acc = np.diff(vels, axis=0) / SUBSTEP_DT
    assert np.hypot(acc[:, 0], acc[:, 1]).max() <= lim.max_accel_xy + 1e-6
    assert np.abs(acc[:, 2]).max() <= lim.max_accel_z + 1e-6
    yaw_rate = (
        np.abs([wrap_angle(b - a) for a, b in zip(poses[:-1, 3], poses[1:, 3], strict=True)])
        / SUBSTEP_DT
    )
    assert yaw_rate.max() <= lim.max_yaw_rate + 1e-6
    assert (
        poses[:, 2].min() >= lim.min_altitude - EPS and poses[:, 2].max() <= lim.max_altitude + EPS
    )
    # It did move a lot, so the limits were binding rather than trivially met.
    assert speed_xy.max() > 0.9 * lim.max_speed_xy


def test_feasible_steady_command_is_tracked():
    # 1.5 m/s along x and a gentle climb: after the ramp-up each step moves ~3.75 m.
    delta = [3.75, 0.0, 0.5, math.radians(5)]
    poses, _ = fly([delta] * 8)
    per_step = poses[:: int(STEP_DT / SUBSTEP_DT)]
    moves = np.diff(per_step[:, 0])
    assert abs(moves[-1] - 3.75) < 0.05
    assert abs(wrap_angle(per_step[-1, 3] - per_step[-2, 3]) - math.radians(5)) < 1e-6


def test_clamp_delta_envelope():
    d = clamp_delta(np.array([30.0, 40.0, -9.0, 3.0]))
    assert math.hypot(d[0], d[1]) == np.float64(UAV_LIMITS.max_step_xy)
    assert d[0] / d[1] == 30 / 40  # direction kept
    assert d[2] == -UAV_LIMITS.max_step_z and d[3] == UAV_LIMITS.max_step_yaw


def test_vectorised_simulation_matches_the_follower():
    rng = np.random.default_rng(3)
    deltas = np.array([clamp_delta(d) for d in rng.normal(0, 3, size=(6, 4))])
    f = WaypointFollower()
    f.reset(np.array([1.0, 2.0, 12.0, 0.3]))
    f.command(np.array([2.0, 1.0, 0.0, 0.0]))
    for _ in range(25):
        f.substep()
    pos, vel = f.state.position.copy(), f.state.velocity.copy()
    paths, _ = simulate_steps(pos, vel, deltas[:, :3])
    for d, path in zip(deltas, paths, strict=True):
        g = WaypointFollower()
        g.reset(np.array([*pos, 0.0]))
        g.state.velocity = vel.copy()
        g.command(np.array([*d[:3], 0.0]))
        for k in range(path.shape[0]):
            s = g.substep()
            np.testing.assert_allclose(s.position, path[k], atol=1e-9)
