"""Window builder, long-occlusion miner, bucket priority rule and curriculum sampler."""

from __future__ import annotations

import math

import numpy as np
import pytest
from cosfly_policy.training.buckets import (
    CurriculumSampler,
    CurriculumWeights,
    assign_bucket,
    curriculum_probabilities,
)
from cosfly_policy.training.windows import (
    DEFAULT_RULE,
    LONG_OCCLUSION_RULE,
    Trajectory,
    WindowIndex,
    build_windows,
    keep_trajectory,
    mine_long_occlusion,
    target_chunk,
)

F = 100  # frames; windows end at 4..59 (40 future frames are needed)


def straight_trajectory(visible: np.ndarray | None = None) -> Trajectory:
    poses = np.zeros((F, 4))
    poses[:, 0] = 0.4 * np.arange(F)  # 2 m per decision step along +x
    poses[:, 2] = 12.0
    boxes = np.tile([480.0, 400.0, 520.0, 500.0], (F, 1))  # 36 px tall
    return Trajectory(
        trajectory_id="t",
        poses=poses,
        visible=np.ones(F, bool) if visible is None else visible,
        boxes=boxes,
        clearance=np.full(F, 20.0),
    )


def test_every_frame_with_a_full_future_is_a_window_when_all_visible():
    windows = build_windows(straight_trajectory())
    assert [w.end_frame for w in windows] == list(range(4, F - 40))


def test_window_builder_and_miner_counts_on_an_occlusion():
    # Frames 30..36 invisible: a 7-frame occlusion.
    visible = np.ones(F, bool)
    visible[30:37] = False
    traj = straight_trajectory(visible)
    default = {w.end_frame: w for w in build_windows(traj, DEFAULT_RULE)}
    relaxed = {w.end_frame: w for w in build_windows(traj, LONG_OCCLUSION_RULE)}
    # History = frames end-4..end-1. Default admits at most 2 invisible history frames.
    # end 33: history 29..32 has 3 invisible -> rejected by default, kept by the miner.
    assert 33 not in default and 33 in relaxed
    # end 34..37: history fully invisible (4 of 4) and the current frame too for 34..36.
    for end in (34, 35, 36):
        assert relaxed[end].n_invisible == 5 and relaxed[end].n_invisible_history == 4
    # Hand count: default rejects ends whose history holds >= 3 of frames 30..36:
    # ends 33..38 (history 29-32 .. 34-37); end 39's history 35-38 has only 2.
    rejected = sorted(set(range(4, F - 40)) - set(default))
    assert rejected == list(range(33, 39))
    mined = mine_long_occlusion(traj)
    assert [w.end_frame for w in mined] == rejected
    five_of_five = [w for w in mined if w.n_invisible == 5]
    four_of_five = [w for w in mined if w.n_invisible == 4]
    assert [w.end_frame for w in five_of_five] == [34, 35, 36]
    assert [w.end_frame for w in four_of_five] == [33, 37]


def test_miner_drops_windows_with_a_large_altitude_jump():
    visible = np.ones(F, bool)
    visible[30:37] = False
    traj = straight_trajectory(visible)
    traj.poses[76:, 2] = 16.0  # a 4 m climb at frame 76
    mined = {w.end_frame for w in mine_long_occlusion(traj)}
    # Window end e spans frames e-4 .. e+40: it sees the climb when e + 40 >= 76.
    assert mined == {33, 34, 35}  # 36..38 reach frame 76 and are dropped


def test_trajectory_filter():
    traj = straight_trajectory()
    assert keep_trajectory(traj)
    traj.n_bad = 5
    assert not keep_trajectory(traj)
    traj.n_bad, traj.collided = 0, True
    assert not keep_trajectory(traj)


def test_target_chunk_is_the_per_step_expert_displacement():
    traj = straight_trajectory()
    traj.poses[:, 3] = np.linspace(math.pi - 0.05, math.pi + 0.35, F)  # crosses +-pi
    chunk = target_chunk(traj.poses, 10)
    np.testing.assert_allclose(chunk[:, 0], 2.0, atol=1e-5)
    assert np.all(np.abs(chunk[:, 3]) < 0.1)  # wrapped, not ~2 pi


def _window(end: int, traj: Trajectory) -> WindowIndex:
    inputs = traj.visible[end - 4 : end + 1]
    return WindowIndex("t", end, int((~inputs).sum()), int((~inputs[:-1]).sum()))


@pytest.mark.parametrize(
    "edit, expected",
    [
        (lambda t: None, "cruise"),
        (lambda t: t.visible.__setitem__(slice(16, 21), False), "long_occ"),
        (lambda t: t.visible.__setitem__(slice(19, 20), False), "short_occ"),
        (lambda t: t.poses.__setitem__((slice(None), 3), np.linspace(0, 1.5, F)), "sharp_turn"),
        (lambda t: t.poses.__setitem__((slice(None), 3), np.linspace(0, 0.6, F)), "turn"),
        (lambda t: t.boxes.__setitem__((slice(None), 3), 420.0), "small_alt"),
    ],
)
def test_bucket_of_constructed_windows(edit, expected):
    traj = straight_trajectory()
    edit(traj)
    assert assign_bucket(traj, _window(20, traj)) == expected


def test_bucket_priority_order():
    traj = straight_trajectory()
    traj.poses[:, 3] = np.linspace(0, 1.5, F)  # sharp turn ...
    assert assign_bucket(traj, _window(20, traj)) == "sharp_turn"
    traj.clearance[:] = 5.0  # ... near an obstacle: avoidance outranks the turn
    assert assign_bucket(traj, _window(20, traj)) == "avoid_loose"
    traj.clearance[:] = 2.0
    assert assign_bucket(traj, _window(20, traj)) == "avoid_tight"
    traj.visible[16:21] = False  # long occlusion outranks everything
    assert assign_bucket(traj, _window(20, traj)) == "long_occ"


def test_curriculum_frequencies_match_the_weights():
    buckets = ["cruise"] * 400 + ["turn"] * 400 + ["avoid_loose"] * 400 + ["avoid_tight"] * 400
    buckets += ["long_occ"] * 50
    sampler = CurriculumSampler(buckets, seed=3)
    draws = np.asarray(buckets)[sampler.sample(200_000)]
    freq = {b: np.mean(draws == b) for b in set(buckets)}
    assert freq["long_occ"] == pytest.approx(0.15, abs=0.005)
    # 85% over cruise/turn/loose/tight in 1 : 1.5 : 2 : 3 (equal counts per bucket).
    share = 0.85 / 7.5
    for bucket, weight in [("cruise", 1), ("turn", 1.5), ("avoid_loose", 2), ("avoid_tight", 3)]:
        assert freq[bucket] == pytest.approx(weight * share, abs=0.006)


def test_curriculum_is_seeded_and_rejects_empty_or_unknown_buckets():
    buckets = ["cruise", "turn", "long_occ"]
    a = CurriculumSampler(buckets, seed=1).sample(50)
    b = CurriculumSampler(buckets, seed=1).sample(50)
    np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="empty"):
        curriculum_probabilities([])
    with pytest.raises(ValueError, match="unknown"):
        curriculum_probabilities(["cruise", "hover"])
    only_long = curriculum_probabilities(["long_occ", "long_occ"], CurriculumWeights())
    np.testing.assert_allclose(only_long, [0.5, 0.5])
