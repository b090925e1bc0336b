"""Open-loop metrics and evaluator on constructed predictions (answers worked out by hand)."""

from __future__ import annotations

import numpy as np
import pytest
from cosfly_eval.openloop import evaluate_policy, openloop_table, rebalance, windows_from_rollout
from cosfly_policy.interface import Prediction

from cosfly_eval import metrics as m


def test_displacement_errors_over_implied_waypoints():
    true = np.zeros((8, 4))
    pred = np.zeros((8, 4))
    pred[:, 0] = 1.0  # waypoints (k, 0, 0): errors 1..8
    pred[:, 3] = 0.5  # yaw does not enter the position errors
    ade, first, final = m.displacement_errors(pred, true)
    assert (ade, first, final) == pytest.approx((4.5, 1.0, 8.0))
    # An offset in the first delta shifts every implied waypoint by the same 2 m.
    pred = np.zeros((8, 4))
    pred[0, 2] = 2.0
    assert m.displacement_errors(pred, true) == pytest.approx([2.0, 2.0, 2.0])
    # Batched: (N, 8, 4) -> (N, 3)
    assert m.displacement_errors(np.stack([pred, true]), np.stack([true, true])).shape == (2, 3)


def test_box_iou_and_centre_error_in_pixels():
    a = np.array([0, 0, 100, 100.0])
    assert m.box_iou(a, np.array([50, 0, 150, 100.0])) == pytest.approx(1 / 3)
    assert m.box_iou(a, a) == pytest.approx(1.0)
    assert m.box_iou(a, np.array([200, 200, 300, 300.0])) == 0.0
    assert m.box_iou(np.zeros(4), np.zeros(4)) == 0.0
    # Centres (50, 50) and (150, 50) on the grid: 100/1000 of 640 px = 64 px.
    assert m.centre_error_px(a, np.array([100, 0, 200, 100.0])) == pytest.approx(64.0)
    # Vertically 100/1000 of 360 px = 36 px.
    assert m.centre_error_px(a, np.array([0, 100, 100, 200.0])) == pytest.approx(36.0)


def test_vis_f1_visible_is_positive_threshold_half():
    prob = [0.9, 0.5, 0.2, 0.7]
    truth = [True, True, True, False]  # predicted [T, T, F, T]: tp 2, fp 1, fn 1
    assert m.vis_f1(prob, truth) == pytest.approx(4 / 6)
    assert m.vis_f1([0.1, 0.2], [False, False]) != m.vis_f1([0.1, 0.2], [False, False])  # NaN
    assert m.vis_f1([0.9], [True]) == 1.0


def test_window_grades():
    grades = [
        m.grade_window(v)
        for v in ([1, 1, 1, 1], [0, 1, 1, 1], [0, 1, 0, 1], [0, 0, 0, 1], [0, 0, 0, 0])
    ]
    assert grades == ["Easy", "Medium", "Medium", "Hard", "Hard"]


def test_rebalance_hits_the_mix_keeps_short_grades_and_is_seeded():
    grades = ["Easy"] * 100 + ["Medium"] * 20 + ["Hard"] * 5
    idx = rebalance(grades, total=40, seed=3)
    picked = [grades[i] for i in idx]
    assert picked.count("Easy") == 20 and picked.count("Medium") == 12
    assert picked.count("Hard") == 5  # 8 wanted, 5 available: all kept
    assert len(set(idx.tolist())) == idx.size
    assert np.array_equal(idx, rebalance(grades, total=40, seed=3))
    assert not np.array_equal(idx, rebalance(grades, total=40, seed=4))


class StepPolicy:
    """Predicts 1 m per step in x, the given box, visibility 0.9; fails on decision 3."""

    name = "step-policy"

    def __init__(self, box):
        self.box = np.asarray(box, np.float32)
        self.resets = 0

    def reset(self):
        self.resets += 1

    def predict(self, window):
        if window.step == 3:
            raise RuntimeError("model fault")
        chunk = np.zeros((8, 4), np.float32)
        chunk[:, 0] = 1.0
        return Prediction(box=self.box, visibility=0.9, chunk=chunk)


def rollout():
    """60 frames; the UAV moves 0.4 m per frame in x (2 m per step). Windows k = 0..3.
    History invisible: window 1 (frames 5..8) has 3 -> Hard, window 2 (10..13) has 1 ->
    Medium, windows 0 and 3 Easy. Current frame 9 (window 1) invisible and out of view."""
    t = 60
    frames = np.broadcast_to(np.zeros((1, 360, 640, 3), np.uint8), (t, 360, 640, 3))
    poses = np.zeros((t, 4))
    poses[:, 0] = 0.4 * np.arange(t)
    poses[:, 2] = 20.0
    boxes = np.tile([100.0, 100.0, 200.0, 300.0], (t, 1))
    visible = np.ones(t, bool)
    visible[[5, 6, 7, 9, 10]] = False
    boxes[9] = 0.0
    return windows_from_rollout(
        frames, poses, boxes, visible, "Follow the pedestrian in red.", "seen-test", "ep-1"
    )


def test_windows_from_rollout_truth():
    samples = rollout()
    assert [s.window.step for s in samples] == [0, 1, 2, 3]
    assert [s.grade for s in samples] == ["Easy", "Hard", "Medium", "Easy"]
    assert np.allclose(samples[0].chunk, [[2.0, 0, 0, 0]] * 8)
    samples[0].window.validate()
    assert samples[1].visible is False and samples[2].visible is True


def test_evaluate_policy_by_hand():
    # Non-hold windows: errors k -> ADE 4.5, First 1, Final 8. The hold (window 3) predicts
    # zeros against 2 m steps: ADE 9, First 2, Final 16.
    res = evaluate_policy(StepPolicy([100, 100, 200, 300]), rollout(), progress=False)
    s = res["all"]
    assert s["windows"] == 4 and s["holds"] == 1
    assert s["ade"] == pytest.approx((3 * 4.5 + 9) / 4)
    assert s["first_de"] == pytest.approx((3 * 1 + 2) / 4)
    assert s["final_de"] == pytest.approx((3 * 8 + 16) / 4)
    assert s["grades"]["Easy"]["ade"] == pytest.approx((4.5 + 9) / 2)
    assert s["grades"]["Medium"]["ade"] == pytest.approx(4.5)
    assert s["grades"]["Hard"]["ade"] == pytest.approx(4.5)
    # Boxes scored where the target is in view (windows 0, 2, 3): IoU 1, 1, 0 (the hold's
    # empty box); centre error 0, 0 and |(150, 200) grid| = (96, 72) px -> 120 px.
    assert s["boxes_scored"] == 3
    assert s["iou"] == pytest.approx(2 / 3)
    assert s["centre_px"] == pytest.approx(40.0)
    # Visibility: TP (w0), FP (w1), TP (w2), FN (the hold, w3) -> F1 = 4/6.
    assert s["vis_f1"] == pytest.approx(4 / 6)
    assert res["splits"]["seen-test"]["windows"] == 4
    table = openloop_table([res])
    assert table.splitlines()[0].startswith(
        "| Method | ADE (m)↓ Overall | Easy | Medium | Hard | First DE"
    )
    assert (
        "| step-policy | 5.6250 | 6.7500 | 4.5000 | 4.5000 | 1.2500 | 10.0000 | 0.667 | 40.0 | 0.667 |"
        in table
    )
