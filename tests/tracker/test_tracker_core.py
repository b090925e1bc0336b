"""TrackerCore without ROS: one decision per step, the window it builds, the two history
protocols, episode resets, and every bad input turning into a logged, finite hold."""

from __future__ import annotations

import math

import numpy as np
import pytest
from cosfly_policy.interface import Prediction, Window
from cosfly_policy.tracker_core import (
    ABORTED,
    DONE,
    FRAME_NS,
    RUNNING,
    TrackerConfig,
    TrackerCore,
)
from cosfly_sim.limits import ACTION_HORIZON, UAV_LIMITS

W, H = 640, 360
PROMPT = "Follow the pedestrian in the red jacket and dark trousers."


class RecordingPolicy:
    """A tiny policy: the box encodes the step, the chunk is a constant delta."""

    name = "recording"

    def __init__(self, delta=(1.0, 0.5, 0.0, 0.1), visibility=0.9):
        self.windows: list[Window] = []
        self.resets = 0
        self.delta = np.asarray(delta, np.float64)
        self.visibility = visibility

    def reset(self) -> None:
        self.resets += 1

    def predict(self, window: Window) -> Prediction:
        self.windows.append(window)
        k = window.step
        return Prediction(
            box=np.array([100.0 + k, 200.0, 140.0 + k, 300.0]),
            visibility=self.visibility,
            chunk=np.tile(self.delta, (ACTION_HORIZON, 1)),
        )


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class Harness:
    def __init__(self, policy=None, history_source="truth", prompt=PROMPT, policy_error=""):
        self.policy = RecordingPolicy() if policy is None and not policy_error else policy
        self.logs: list[tuple[str, str]] = []
        self.clock = FakeClock()
        self.core = TrackerCore(
            self.policy,
            "test-policy",
            TrackerConfig(history_source=history_source),
            log=lambda level, msg: self.logs.append((level, msg)),
            policy_error=policy_error,
            now=self.clock,
        )
        if prompt is not None:
            self.core.on_prompt(prompt)

    def image(self, f, width=W, height=H, encoding="rgb8", step=None, nbytes=None):
        step = width * 3 if step is None else step
        data = np.full(step * height if nbytes is None else nbytes, f % 256, np.uint8)
        return self.core.on_image(f * FRAME_NS, width, height, encoding, step, data.tobytes())

    def pose(self, f, position=None, orientation=(0.0, 0.0, 0.0, 1.0)):
        position = (float(f), 2.0 * f, 20.0) if position is None else position
        return self.core.on_pose(f * FRAME_NS, position, orientation)

    def truth(self, f, bbox=None, visible=None):
        bbox = (10.0 * f, 20.0, 10.0 * f + 30.0, 80.0) if bbox is None else bbox
        visible = (f % 3 != 0) if visible is None else visible
        return self.core.on_truth(f, f * FRAME_NS, bbox, visible)

    def frame(self, f, **bad):
        out = []
        out += self.image(f, **bad.get("image", {}))
        out += self.truth(f, **bad.get("truth", {}))
        out += self.pose(f, **bad.get("pose", {}))
        return out

    def step(self, k, bad_frame=None, **bad):
        out = []
        for f in range(5 * k, 5 * k + 5):
            out += self.frame(f, **(bad if f == bad_frame else {}))
        return out

    def warnings(self) -> str:
        return "\n".join(msg for level, msg in self.logs if level in ("warn", "error"))


def assert_hold(d, reason_part: str):
    assert d.hold, "expected a hold"
    assert reason_part in d.hold, d.hold
    assert d.visibility == 0.0
    assert np.all(d.executed == 0.0)
    assert np.all(d.action_chunk == 0.0)
    assert d.all_finite()


def test_one_decision_per_step_with_the_newest_frame_stamp():
    h = Harness()
    decisions = []
    for k in range(3):
        for f in range(5 * k, 5 * k + 5):
            got = h.frame(f)
            # Nothing is decided before the step's last input has arrived.
            assert got == [] or f == 5 * k + 4
            decisions += got
    assert [d.step for d in decisions] == [0, 1, 2]
    assert [d.stamp_ns for d in decisions] == [4 * FRAME_NS, 9 * FRAME_NS, 14 * FRAME_NS]
    assert len(h.policy.windows) == 3
    # Late truth for a decided frame and a repeated poll decide nothing more.
    assert h.truth(14) == [] and h.core.poll() == []
    h.clock.t += 100.0
    assert h.core.poll() == []
    for d in decisions:
        assert not d.hold and d.all_finite()
        assert d.horizon == ACTION_HORIZON and d.action_chunk.shape == (ACTION_HORIZON * 4,)
        assert d.policy == "test-policy" and d.frame_id == "map"
        assert d.latency_ms >= 0.0


def test_window_order_and_contents_regardless_of_arrival_order():
    h = Harness()
    rng = np.random.default_rng(0)
    messages = [(kind, f) for f in range(5, 10) for kind in ("image", "pose", "truth")]
    out = []
    h.step(0)
    for i in rng.permutation(len(messages)):
        kind, f = messages[i]
        out += getattr(h, kind)(f)
    assert [d.step for d in out] == [1]
    w = h.policy.windows[-1]
    assert w.step == 1 and w.stamp == pytest.approx(9 * 0.5)
    assert w.frames.shape == (5, H, W, 3) and w.frames.dtype == np.uint8
    # Oldest first: the frame index is painted into the pixels.
    assert [int(fr[0, 0, 0]) for fr in w.frames] == [5, 6, 7, 8, 9]
    np.testing.assert_allclose(w.poses[:, 0], [5, 6, 7, 8, 9])
    np.testing.assert_allclose(w.poses[:, 3], 0.0)
    assert w.prompt == PROMPT


def test_yaw_from_pose_quaternion():
    h = Harness()
    yaw = 1.2
    q = (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))
    for f in range(5):
        h.image(f)
        h.truth(f)
        h.pose(f, orientation=q)
    np.testing.assert_allclose(h.policy.windows[0].poses[:, 3], yaw, atol=1e-9)


def test_history_from_truth_uses_the_previous_frames():
    h = Harness(history_source="truth")
    h.step(0)
    h.step(1)
    w = h.policy.windows[1]
    np.testing.assert_allclose(w.boxes[:, 0], [50.0, 60.0, 70.0, 80.0])
    assert w.visible.tolist() == [f % 3 != 0 for f in range(5, 9)]


def test_history_predicted_feeds_back_the_last_prediction():
    h = Harness(history_source="predicted")
    # Truth is published but must not reach the window in this protocol.
    h.step(0)
    h.step(1)
    h.step(2)
    w0, w1, w2 = h.policy.windows
    assert np.all(w0.boxes == 0) and not w0.visible.any()  # nothing predicted yet
    np.testing.assert_allclose(w1.boxes, np.tile([100.0, 200.0, 140.0, 300.0], (4, 1)))
    assert w1.visible.all()
    np.testing.assert_allclose(w2.boxes[:, 0], 101.0)  # step 1's box, reused for 4 frames


def test_predicted_history_does_not_need_truth():
    h = Harness(history_source="predicted")
    for f in range(5):
        h.image(f)
        out = h.pose(f)
    assert [d.step for d in out] == [0] and not out[0].hold


def test_clamp_and_controller_limit_the_executed_delta():
    h = Harness(policy=RecordingPolicy(delta=(40.0, 0.0, -9.0, 3.0)))
    d0 = h.step(0)[0]
    d1 = h.step(1)[0]
    # The raw chunk is reported before the clamp ...
    np.testing.assert_allclose(d0.action_chunk[:4], [40.0, 0.0, -9.0, 3.0])
    # ... and the executed delta respects speed, acceleration and yaw-rate limits.
    for prev, d in ((np.zeros(4), d0), (d0.executed, d1)):
        assert np.hypot(*d.executed[:2]) <= UAV_LIMITS.max_step_xy + 1e-5
        assert abs(d.executed[3]) <= UAV_LIMITS.max_step_yaw + 1e-6
        dv = np.hypot(*(d.executed[:2] - prev[:2]))
        assert dv <= UAV_LIMITS.max_accel_xy * 2.5**2 + 1e-5
    assert d0.executed[0] > 0 and d0.executed[2] < 0


def test_new_episode_resets_window_policy_and_controller():
    h = Harness(history_source="predicted")
    h.core.on_episode("ep-a", RUNNING)
    h.step(0)
    h.step(1)
    resets = h.policy.resets
    h.core.on_episode("ep-a", RUNNING, step=2, frame=15)  # same episode: no reset
    assert h.policy.resets == resets
    h.core.on_episode("ep-b", RUNNING)
    assert h.policy.resets == resets + 1
    out = h.step(0)  # stamps restart at 0 in the new episode
    assert [d.step for d in out] == [0]
    w = h.policy.windows[-1]
    assert np.all(w.boxes == 0) and not w.visible.any()  # predicted history forgotten


def test_frames_overtaking_the_new_episode_status_are_replayed():
    h = Harness()
    h.core.on_episode("ep-a", RUNNING)
    for k in range(4):
        h.step(k)
    assert h.step(0) == []  # ep-b's first frames before its status: look stale
    out = h.core.on_episode("ep-b", RUNNING)
    assert [d.step for d in out] == [0] and not out[0].hold
    assert [int(fr[0, 0, 0]) for fr in h.policy.windows[-1].frames] == [0, 1, 2, 3, 4]


def test_first_status_adopts_what_was_buffered():
    h = Harness()
    for f in range(3):
        h.frame(f)
    h.core.on_episode("ep-a", RUNNING)  # the start status overtaken by frames 0..2
    out = h.frame(3) + h.frame(4)
    assert [d.step for d in out] == [0] and not out[0].hold
    assert h.policy.resets == 0


def test_new_episode_frames_before_its_status_when_nothing_was_decided():
    h = Harness()
    h.core.on_episode("ep-a", RUNNING)
    h.core.on_episode("ep-a", ABORTED)  # ep-a ends before any decision ...
    for f in range(4):  # ... and ep-b's first frames overtake ep-b's status
        h.frame(f)
    assert h.core.on_episode("ep-b", RUNNING) == []
    out = h.frame(4)
    assert [d.step for d in out] == [0] and not out[0].hold
    assert [int(fr[0, 0, 0]) for fr in h.policy.windows[-1].frames] == [0, 1, 2, 3, 4]


def test_episode_end_logs_latency_statistics_once():
    h = Harness()
    h.core.on_episode("ep-a", RUNNING)
    h.step(0)
    h.step(1)
    h.core.on_episode("ep-a", DONE, step=2, frame=15)
    h.core.on_episode("ep-a", DONE, step=2, frame=15)
    lines = [m for _, m in h.logs if "ended" in m]
    assert len(lines) == 1
    assert "ep-a" in lines[0] and "2 decisions" in lines[0] and "p95" in lines[0]
    stats = h.core.latency_stats()
    assert stats["policy_calls"] == 2 and math.isfinite(stats["p95_ms"])
    # A restart of the same episode id after its end is a new episode.
    h.core.on_episode("ep-a", RUNNING, step=0)
    assert h.core.latency_stats()["decisions"] == 0
    h.core.on_episode("ep-c", ABORTED)
    # The restarted ep-a ends when ep-c replaces it; ep-c ends ABORTED.
    assert sum("ended" in m for _, m in h.logs) == 3


# ---- bad input: each case is a hold with a reason, and the next good step recovers ----

BAD_FRAME_CASES = {
    "wrong size": ({"image": {"width": 320, "height": 180}}, "size 320x180"),
    "wrong encoding": ({"image": {"encoding": "bgr8"}}, "encoding 'bgr8'"),
    "wrong row step": ({"image": {"step": 2000}}, "row step 2000"),
    "truncated data": ({"image": {"nbytes": 1000}}, "1000 data bytes"),
    "nan pose": ({"pose": {"position": (math.nan, 0.0, 20.0)}}, "non-finite pose"),
    "inf quaternion": ({"pose": {"orientation": (0.0, 0.0, math.inf, 1.0)}}, "non-finite pose"),
    "zero quaternion": ({"pose": {"orientation": (0.0, 0.0, 0.0, 0.0)}}, "zero quaternion"),
    "nan truth box": ({"truth": {"bbox": (math.nan, 1.0, 2.0, 3.0)}}, "truth of frame 7 rejected"),
}


@pytest.mark.parametrize("case", list(BAD_FRAME_CASES))
def test_bad_frame_input_is_a_hold(case):
    bad, reason = BAD_FRAME_CASES[case]
    h = Harness()
    h.step(0)
    out = h.step(1, bad_frame=7, **bad)
    assert [d.step for d in out] == [1]  # decided at once: the bad input is accounted for
    assert_hold(out[0], reason)
    assert reason in h.warnings() and "step 1 HOLD" in h.warnings()
    assert len(h.policy.windows) == 1  # the policy never saw the bad window
    good = h.step(2)
    assert len(good) == 1 and not good[0].hold


def test_missing_frame_is_held_after_the_grace_period():
    h = Harness()
    h.step(0)
    out = []
    for f in range(5, 10):
        if f != 6:
            out += h.frame(f)
        else:
            out += h.truth(f) + h.pose(f)  # the image of frame 6 is lost
    assert out == []
    h.clock.t += 0.2
    assert h.core.poll() == []
    h.clock.t += 1.0
    out = h.core.poll()
    assert [d.step for d in out] == [1]
    assert_hold(out[0], "frame 6 missing")
    assert out[0].stamp_ns == 9 * FRAME_NS


def test_lost_newest_frame_is_held_after_the_input_timeout():
    h = Harness()
    for f in range(4):
        h.frame(f)
    h.clock.t += 1.0
    assert h.core.poll() == []  # still within the (longer) input timeout
    h.clock.t += 5.0
    out = h.core.poll()
    assert [d.step for d in out] == [0]
    assert_hold(out[0], "frame 4 missing")
    assert out[0].stamp_ns == 4 * FRAME_NS


def test_a_later_complete_step_forces_the_incomplete_one_first():
    h = Harness()
    for f in range(5):
        if f != 2:
            h.frame(f)
    out = h.step(1)
    assert [d.step for d in out] == [0, 1]
    assert_hold(out[0], "frame 2 missing")
    assert not out[1].hold


def test_stamp_off_the_frame_grid_is_rejected():
    h = Harness()
    assert h.core.on_image(FRAME_NS // 2, W, H, "rgb8", W * 3, bytes(W * H * 3)) == []
    assert "off the 0.5 s frame grid" in h.warnings()
    assert h.core.on_pose(-FRAME_NS, (0, 0, 1), (0, 0, 0, 1)) == []
    assert "before the episode start" in h.warnings()


def test_empty_prompt_is_a_hold():
    h = Harness(prompt="   ")
    out = h.step(0)
    assert_hold(out[0], "empty prompt")
    assert "empty prompt" in h.warnings()
    h.core.on_prompt(PROMPT)
    assert not h.step(1)[0].hold


def test_no_prompt_yet_waits_then_holds():
    h = Harness(prompt=None)
    assert h.step(0) == []
    h.clock.t += 1.0
    out = h.core.poll()
    assert_hold(out[0], "no prompt received")


def test_unloaded_policy_is_a_hold_with_the_load_error():
    h = Harness(policy_error="checkpoint /x/model.safetensors: truncated file")
    out = h.step(0)
    assert_hold(out[0], "policy not loaded (checkpoint /x/model.safetensors: truncated")


class BrokenPolicy:
    name = "broken"

    def __init__(self, mode):
        self.mode = mode

    def reset(self):
        raise RuntimeError("reset broke")

    def predict(self, window):
        if self.mode == "raise":
            raise RuntimeError("CUDA out of memory")
        if self.mode == "nan chunk":
            return Prediction(np.zeros(4), 0.5, np.full((8, 4), np.nan))
        if self.mode == "inf box":
            return Prediction(np.array([0, 0, np.inf, 1.0]), 0.5, np.zeros((8, 4)))
        if self.mode == "nan visibility":
            return Prediction(np.zeros(4), math.nan, np.zeros((8, 4)))
        if self.mode == "float32 overflow":
            return Prediction(np.zeros(4), 0.5, np.full((8, 4), 1e300))
        if self.mode == "wrong shape":
            return Prediction(np.zeros(4), 0.5, np.zeros((7, 4)))
        return {"box": [0, 0, 1, 1]}


@pytest.mark.parametrize(
    "mode,reason",
    [
        ("raise", "policy failed: RuntimeError: CUDA out of memory"),
        ("nan chunk", "non-finite prediction"),
        ("inf box", "non-finite prediction"),
        ("nan visibility", "non-finite prediction"),
        ("float32 overflow", "non-finite prediction"),
        ("wrong shape", "malformed prediction"),
        ("dict", "not a Prediction"),
    ],
)
def test_policy_failures_are_holds(mode, reason):
    h = Harness(policy=BrokenPolicy(mode))
    out = h.step(0)
    assert_hold(out[0], reason)
    h.core.on_episode("ep-x", RUNNING)
    h.core.on_episode("ep-y", RUNNING)  # a failing policy.reset() is logged, not raised
    assert "policy.reset() failed" in h.warnings()


def test_out_of_range_box_and_visibility_are_clipped():
    class Wild(RecordingPolicy):
        def predict(self, window):
            return Prediction(np.array([-50.0, 10.0, 2000.0, 20.0]), 7.0, np.zeros((8, 4)))

    d = Harness(policy=Wild()).step(0)[0]
    assert not d.hold
    np.testing.assert_allclose(d.bbox, [0.0, 10.0, 1000.0, 20.0])
    assert d.visibility == 1.0


def test_random_bad_inputs_never_give_non_finite_outputs():
    rng = np.random.default_rng(7)
    h = Harness(policy=RecordingPolicy(delta=(3.0, -2.0, 1.0, 0.4)))
    decisions = []
    for f in range(60):
        pos = tuple(rng.choice([0.0, 5.0, math.nan, math.inf], size=3))
        if rng.random() < 0.8:
            decisions += h.image(f, width=int(rng.choice([640, 640, 320])))
        decisions += h.truth(f, bbox=tuple(rng.choice([0.0, 500.0, math.nan], size=4)))
        decisions += h.pose(f, position=pos)
        h.clock.t += 0.3
        decisions += h.core.poll()
    h.clock.t += 10.0
    decisions += h.core.poll()
    assert [d.step for d in decisions] == list(range(12))
    assert all(d.all_finite() for d in decisions)
    assert all(d.visibility == 0.0 and np.all(d.executed == 0) for d in decisions if d.hold)


def test_config_rejects_unknown_history_source():
    with pytest.raises(ValueError, match="history_source"):
        TrackerConfig(history_source="oracle")


def test_expert_waits_for_privileged_state_and_flies_its_chunk():
    from cosfly_sim.expert_policy import ExpertPolicy

    logs = []
    core = TrackerCore(
        ExpertPolicy(),
        "expert",
        log=lambda lv, m: logs.append(m),
        needs_privileged=True,
        now=FakeClock(),
    )
    h = Harness()
    h.core = core
    core.on_prompt(PROMPT)
    assert h.step(0) == []  # frames complete, but no privileged state yet
    chunk = np.tile([1.0, -0.5, 0.2, 0.05], (8, 1))
    out = core.on_privileged(
        4 * FRAME_NS, {"expert_chunk": chunk, "truth_bbox": [1, 2, 3, 4], "truth_visible": True}
    )
    assert [d.step for d in out] == [0] and not out[0].hold
    np.testing.assert_allclose(out[0].action_chunk.reshape(8, 4), chunk, rtol=1e-6)
    np.testing.assert_allclose(out[0].bbox, [1, 2, 3, 4])
    assert out[0].visibility == 1.0
    # Without it the decision is a hold once the (longer) input timeout is over.
    h.step(1)
    core.now.t += 1.0
    assert core.poll() == []
    core.now.t += 3.0
    held = core.poll()
    assert_hold(held[0], "no privileged simulator state for frame 9")


def test_the_episodes_final_step_is_not_decided():
    h = Harness()
    h.core.on_episode("ep-short", RUNNING, planned_frames=15)
    out = h.step(0) + h.step(1) + h.step(2)  # frames 10..14 end the episode
    assert [d.step for d in out] == [0, 1]
    assert "step 2: the episode's last frames" in "\n".join(m for _, m in h.logs)
    assert len(h.policy.windows) == 2


def test_truth_re_anchors_the_frame_origin_for_a_continuous_clock():
    """A simulator whose clock does not restart at 0: the first truth (frame 0 at 100 s)
    moves what was buffered to the right frame indices."""
    h = Harness()
    t0 = 200 * FRAME_NS  # 100 s
    h.core.on_image(t0, W, H, "rgb8", W * 3, bytes(W * H * 3))
    h.core.on_pose(t0, (0.0, 0.0, 20.0), (0.0, 0.0, 0.0, 1.0))
    h.core.on_truth(0, t0, (1.0, 2.0, 3.0, 4.0), True)
    out = []
    for f in range(1, 5):
        stamp = t0 + f * FRAME_NS
        out += h.core.on_image(stamp, W, H, "rgb8", W * 3, bytes(W * H * 3))
        out += h.core.on_truth(f, stamp, (1.0, 2.0, 3.0, 4.0), True)
        out += h.core.on_pose(stamp, (0.0, 0.0, 20.0), (0.0, 0.0, 0.0, 1.0))
    assert [(d.step, d.stamp_ns) for d in out] == [(0, t0 + 4 * FRAME_NS)]
    assert "re-anchored at 100.000 s" in "\n".join(m for _, m in h.logs)


def test_a_corrupt_far_future_stamp_does_not_derail_the_episode():
    h = Harness()
    h.step(0)
    far = 10_000 * FRAME_NS
    assert h.core.on_image(far, W, H, "rgb8", W * 3, bytes(W * H * 3)) == []
    assert "jumps" in h.warnings()
    h.clock.t += 10.0
    assert h.core.poll() == []  # nothing was buffered for the bogus step
    out = h.step(1)
    assert [d.step for d in out] == [1] and not out[0].hold
