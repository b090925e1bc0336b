"""Closed-loop metric definitions (DESIGN.md section 2) on hand-built series.

F = planned frames; frames 0..4 are the pre-roll; step k (1-based) ends at frame 5k+4."""

from __future__ import annotations

import numpy as np
import pytest

from cosfly_eval import metrics as m


def series(
    visible,
    planned=180,
    steps=None,
    collision=False,
    vis_frac=None,
    distance=None,
    uav=None,
    expert=None,
):
    visible = np.asarray(visible, bool)
    n = visible.size
    return m.EpisodeSeries(
        visible=visible,
        vis_frac=np.where(visible, 1.0, 0.2) if vis_frac is None else np.asarray(vis_frac, float),
        distance=np.full(n, 28.0) if distance is None else np.asarray(distance, float),
        uav_xyz=np.zeros((n, 3)) if uav is None else np.asarray(uav, float),
        expert_xyz=np.zeros((planned, 3)) if expert is None else np.asarray(expert, float),
        planned_frames=planned,
        steps=m.steps_touched(n) if steps is None else steps,
        collision=collision,
    )


def test_full_visible_episode():
    r = m.evaluate_series(series(np.ones(180, bool)))
    assert (r.sr, r.tcr, r.atf, r.frames, r.steps) == (True, 1.0, 35, 180, 35)
    assert r.occ_rate == 0.0 and r.occ_streak_s == 0.0 and not r.collision


def test_visible_rate_exactly_0p8_succeeds_and_one_frame_less_fails():
    vis = np.ones(180, bool)
    vis[:36] = False  # 144 / 180 = 0.8 visible, the last 5 visible
    r = m.evaluate_series(series(vis))
    assert r.sr is True
    assert r.tcr == pytest.approx(0.8)
    # Steps 1 (frame 9) and 2 (frame 14) invisible: fatal at step 2, one step before it.
    assert r.atf == 1
    vis[36] = False  # 143 / 180
    assert m.evaluate_series(series(vis)).sr is False


def test_last_five_planned_frames_must_be_visible():
    vis = np.ones(180, bool)
    vis[175] = False  # 179/180 visible, but frame 175 is among the last 5
    r = m.evaluate_series(series(vis))
    assert r.sr is False
    assert r.tcr == pytest.approx(175 / 180)
    vis = np.ones(180, bool)
    vis[174] = False  # just before the last 5: fine
    assert m.evaluate_series(series(vis)).sr is True


def test_collision_in_the_first_step():
    # Collided during step 1: frames 0..6 exist, all visible.
    r = m.evaluate_series(series(np.ones(7, bool), steps=1, collision=True))
    assert r.sr is False and r.collision
    assert r.atf == 0
    assert r.tcr == pytest.approx(7 / 180)
    assert r.frames == 7 and r.steps == 1
    # Same when the reported step count does not include the colliding step: the frames
    # (frames 5 and 6 belong to step 1) still place the collision in step 1.
    r = m.evaluate_series(series(np.ones(7, bool), steps=0, collision=True))
    assert r.atf == 0 and r.steps == 1


def test_collision_later_counts_the_steps_before_it():
    # Collision during step 10 (frames 0..51 executed), everything visible.
    r = m.evaluate_series(series(np.ones(52, bool), steps=10, collision=True))
    assert r.atf == 9
    assert r.sr is False


def test_consecutive_invisible_steps_before_a_collision_win():
    vis = np.ones(60, bool)
    vis[14] = vis[19] = False  # steps 2 and 3 end invisible -> fatal at step 3
    r = m.evaluate_series(series(vis, steps=11, collision=True))
    assert r.atf == 2


def test_all_frames_invisible():
    r = m.evaluate_series(series(np.zeros(180, bool)))
    assert r.sr is False and r.tcr == 0.0
    assert r.atf == 1  # steps 1 and 2 invisible: fatal at step 2
    assert r.occ_rate == 1.0 and r.occ_streak_s == 90.0


def test_early_end_fails_and_unexecuted_frames_count_invisible():
    # Aborted after 100 frames (19 steps), everything visible: 100/180 < 0.8 and the last 5
    # planned frames were never executed.
    r = m.evaluate_series(series(np.ones(100, bool), steps=19))
    assert r.sr is False
    assert r.tcr == pytest.approx(100 / 180)
    assert r.atf == 19  # no fatal failure: all executed steps
    # Even a 175-frame run that is visible throughout misses the last five frames.
    assert m.success(np.ones(175, bool), 180, collision=False) is False


def test_out_of_view_but_unoccluded_frames():
    # F = 20 (3 steps). Frames 3..6 out of view: not visible, but rays clear and in range,
    # so not occluded. 16/20 = 0.8 visible, the last 5 visible.
    vis = np.ones(20, bool)
    vis[3:7] = False
    r = m.evaluate_series(series(vis, planned=20, vis_frac=np.ones(20), distance=np.full(20, 28.0)))
    assert r.sr is True
    assert r.occ_rate == 0.0 and r.occ_streak_s == 0.0
    assert r.tcr == pytest.approx(13 / 20)  # frames 7..19
    assert r.atf == 3  # end frames 9, 14, 19 visible


def test_isolated_invisible_steps_are_not_fatal():
    vis = np.ones(180, bool)
    vis[[9, 19, 29]] = False  # steps 1, 3, 5 end invisible, never two in a row
    r = m.evaluate_series(series(vis))
    assert r.atf == 35
    assert r.sr is True  # 177/180 visible, the last five visible
    vis[[10, 11, 12, 13, 14]] = False  # now steps 1 and 2 are both invisible
    assert m.evaluate_series(series(vis)).atf == 1


def test_step_visibility_uses_the_step_end_frame():
    vis = np.ones(30, bool)
    vis[[5, 6, 7, 8]] = False  # inside step 1 but not its end frame 9
    assert m.step_visibility(vis, 5).tolist() == [True, True, True, True, True]
    vis[9] = False
    assert m.step_visibility(vis, 5).tolist() == [False, True, True, True, True]
    # A step whose end frame was not executed is invisible.
    assert m.step_visibility(np.ones(12, bool), 2).tolist() == [True, False]


def test_rollout_ade_and_standoff_error():
    uav = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 12.0], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0]])
    expert = np.zeros((6, 3))
    expert[2] = [1.0, 1.0, 1.0]
    # |(3,4,0)| = 5, |(0,0,12)| = 12, 0, 0 -> 17/4; expert poses 4, 5 (unexecuted) unused.
    assert m.rollout_ade(uav, expert) == pytest.approx(17 / 4)
    assert m.standoff_error([26.0, 30.0, 28.0, 24.0]) == pytest.approx(2.0)
    with pytest.raises(ValueError):
        m.rollout_ade(uav, expert[:3])


def test_occlusion_flag_definition():
    vis_frac = np.array([0.6, 0.4, 1.0, 1.0, 1.0, 0.6000000238418579])  # last: float32 3/5
    dist = np.array([28.0, 28.0, 2.0, 50.0, 49.9, 10.0])
    assert m.occluded(vis_frac, dist).tolist() == [False, True, True, True, False, False]
    occ_fr = np.array([1, 0.2, 0.2, 0.2, 1, 0.2, 0.2, 1])
    assert m.occlusion_rate(occ_fr, np.full(8, 28.0)) == pytest.approx(5 / 8)
    assert m.occlusion_streak_s(occ_fr, np.full(8, 28.0)) == pytest.approx(1.5)


def test_episode_grades():
    assert [m.grade_episode(x) for x in (0.0, 0.049, 0.05, 0.199, 0.2, 0.7, 0.71)] == [
        "Easy", "Easy", "Medium", "Medium", "Hard", "Hard", None,
    ]  # fmt: skip


def test_longest_run():
    assert m.longest_run([]) == 0
    assert m.longest_run([False, False]) == 0
    assert m.longest_run([True, False, True, True, True, False, True, True]) == 3
    assert m.longest_run([True] * 4) == 4


def test_series_length_mismatch_is_an_error():
    s = series(np.ones(10, bool))
    s.distance = np.full(9, 28.0)
    with pytest.raises(ValueError, match="distance"):
        m.evaluate_series(s)
