"""Bad input through a RUNNING tracker node process: it stays alive, answers every decision
step exactly once, publishes holds (zero delta, visibility 0, finite values) for what it
cannot decide safely, and logs a line that says why."""

from __future__ import annotations

import math
import subprocess

import pytest
from tracker_ros_helpers import PROMPT, FakeSim, assert_finite_output, assert_hold, stamp_ns

# grace_s: how long a step may wait for its late inputs; 0.3 s held step 0 once on a
# loaded 2-core machine, so leave room (the missing-frame case still holds after it).
FAST = {"grace_s": 1.0, "input_timeout_s": 3.0}


def _expect_step(sim: FakeSim, k: int) -> tuple:
    assert sim.wait_outputs(k + 1), f"no output for step {k}; got {[o.step for o in sim.outputs]}"
    out, cmd = sim.outputs[k], sim.commands[k]
    assert out.step == k
    assert stamp_ns(out) == stamp_ns(cmd) == (5 * k + 4) * 500_000_000  # newest frame's stamp
    assert cmd.header.frame_id == "map"
    assert_finite_output(out)
    return out, cmd


def test_help_lists_parameters_and_topics():
    result = subprocess.run(
        ["ros2", "run", "cosfly_policy", "tracker", "--help"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0
    for word in (
        "policy",
        "checkpoint",
        "history_source",
        "device",
        "/cosfly/cmd/waypoint",
        "/cosfly/viz/boxes",
        "example",
    ):
        assert word in result.stdout


def test_running_node_turns_each_bad_input_into_a_logged_hold(launch, ros_node):
    tracker = launch("cosfly_policy", "tracker", params={"policy": "servo", **FAST})
    sim = FakeSim(ros_node)
    assert sim.wait_for_tracker(), tracker.log()
    assert sim.handshake("node-bad-input"), tracker.log()
    sim.prompt(PROMPT)
    sim.spin(0.3)

    sim.step(0)
    out, _ = _expect_step(sim, 0)
    assert out.policy == "servo" and out.visibility > 0.0  # a real decision

    cases = [  # (step, how to break it, the log text that must explain the hold)
        (
            1,
            lambda: sim.step(1, bad_frame=7, image={"width": 320, "height": 180}),
            "frame 7 rejected: size 320x180, expected 640x360",
        ),
        (
            2,
            lambda: sim.step(2, bad_frame=12, image={"encoding": "bgr8"}),
            "frame 12 rejected: encoding 'bgr8'",
        ),
        (
            3,
            lambda: sim.step(3, bad_frame=17, image={"step": 2000}),
            "frame 17 rejected: row step 2000",
        ),
        (
            4,
            lambda: sim.step(4, bad_frame=22, pose_x=math.nan),
            "pose of frame 22 rejected: non-finite pose",
        ),
        (5, lambda: sim.step(5, bad_frame=27, skip_image=True), "step 5 HOLD: frame 27 missing"),
    ]
    for k, publish_bad, reason in cases:
        publish_bad()
        out, cmd = _expect_step(sim, k)
        assert_hold(out, cmd)
        assert sim.node.spin_until(lambda r=reason: r in tracker.log(), 5.0), tracker.log()
        assert tracker.alive()

    sim.prompt("")
    sim.spin(0.3)
    sim.step(6)
    out, cmd = _expect_step(sim, 6)
    assert_hold(out, cmd)
    assert sim.node.spin_until(lambda: "step 6 HOLD: empty prompt" in tracker.log(), 5.0)

    sim.prompt(PROMPT)
    sim.spin(0.3)
    sim.step(7)
    out, _ = _expect_step(sim, 7)
    assert out.visibility > 0.0  # recovered

    sim.spin(1.0)  # nothing more arrives: exactly one output per decision step
    assert [o.step for o in sim.outputs] == list(range(8))
    assert len(sim.commands) == 8
    # Viz: a truth box for the frames and a predicted box for the real decisions, in pixels.
    truth = [m for m in sim.markers if m.ns == "truth"]
    predicted = [m for m in sim.markers if m.ns == "predicted"]
    assert truth and predicted
    xs = [p.x for p in truth[0].points]
    assert min(xs) == pytest.approx(450 * 0.64) and max(xs) == pytest.approx(470 * 0.64)
    assert truth[0].header.frame_id == "uav/camera_optical"
    assert tracker.alive()


@pytest.mark.parametrize("case", ["missing", "truncated", "other-config"])
def test_bad_checkpoint_keeps_the_node_alive_publishing_holds(case, launch, ros_node, tmp_path):
    from tracker_checkpoints import bad_checkpoint

    path, expected_log = bad_checkpoint(case, tmp_path)
    tracker = launch(
        "cosfly_policy", "tracker", params={"policy": "cosfly-vla", "checkpoint": str(path), **FAST}
    )
    sim = FakeSim(ros_node)
    assert sim.wait_for_tracker(), tracker.log()
    assert sim.node.spin_until(lambda: "Every decision will be a HOLD" in tracker.log(), 10.0)
    log = tracker.log()
    assert "cannot load policy 'cosfly-vla'" in log and expected_log in log, log
    assert sim.handshake(f"bad-checkpoint-{case}"), tracker.log()
    sim.prompt(PROMPT)
    sim.spin(0.2)
    sim.step(0)
    out, cmd = _expect_step(sim, 0)
    assert_hold(out, cmd)
    assert sim.node.spin_until(lambda: "step 0 HOLD: policy not loaded" in tracker.log(), 5.0)
    assert tracker.alive()


def test_unknown_policy_name_is_logged_and_held(launch, ros_node):
    tracker = launch("cosfly_policy", "tracker", params={"policy": "magic", **FAST})
    sim = FakeSim(ros_node)
    assert sim.wait_for_tracker(), tracker.log()
    assert sim.handshake("unknown-policy"), tracker.log()
    sim.prompt(PROMPT)
    sim.spin(0.2)
    sim.step(0)
    out, cmd = _expect_step(sim, 0)
    assert_hold(out, cmd)
    assert "unknown policy 'magic'" in tracker.log()
    assert tracker.alive()
