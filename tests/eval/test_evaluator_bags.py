"""The bag evaluator on bags written here with rosbags' Writer (not the recorder); the
expected metrics are worked out by hand in the comments.

Episodes use F = 20 planned frames (3 decision steps; step k ends at frame 5k+4)."""

from __future__ import annotations

import numpy as np
import pytest
from cosfly_eval.episodes import ABORTED, COLLISION
from cosfly_eval.evaluator import evaluate_bags
from cosfly_eval.synth_bag import SynthEpisode, episode_messages, write_bag
from cosfly_sim.topics import TOPIC_PATH, TOPIC_STATUS, TOPIC_TRUTH

F = 20


def ep_a(**kw) -> SynthEpisode:
    """Done, 20 frames; frames 3..6 out of view (not visible, not occluded); the UAV starts
    on the expert's start pose, then flies 5 m off it every frame; distance 30 m.
    SR: 16/20 = 0.8 visible, last 5 visible -> True. TCR: frames 7..19 -> 13/20.
    ATF: end frames 9, 14, 19 visible -> 3. ADE 19 * 5 / 20 = 4.75. dErr 2. occ_rate 0."""
    vis = np.ones(F, bool)
    vis[3:7] = False
    uav = np.tile([3.0, 4.0, 20.0], (F, 1))
    expert = np.tile([0.0, 0.0, 20.0], (F, 1))
    expert[0] = uav[0]  # both start at the episode's start pose
    args = dict(
        episode_id="seen-test-0001", visible=vis, planned_frames=F, vis_frac=np.ones(F),
        in_view=vis, distance=np.full(F, 30.0), uav_xyz=uav, expert_xyz=expert,
        difficulty="Easy", policy="servo",
    )  # fmt: skip
    args.update(kw)
    return SynthEpisode(**args)


def ep_b(**kw) -> SynthEpisode:
    """Collision during step 2: frames 0..11; frame 9 (end of step 1) occluded.
    SR False. TCR: frames 0..8 -> 9/20. ATF: collision at step 2 -> 1 step before it.
    occ_rate 1/12, occ_streak_s 0.5. UAV on the expert path -> ADE 0; distance 28 -> dErr 0."""
    vis = np.ones(12, bool)
    vis[9] = False
    args = dict(
        episode_id="unseen-test-0002", visible=vis, planned_frames=F, steps=2, state=COLLISION,
        suite="unseen-test", difficulty="Hard", occ_rate=0.31, map_family="suburb", policy="servo",
    )  # fmt: skip
    args.update(kw)
    return SynthEpisode(**args)


def check_a(r):
    assert r.valid and r.reason == ""
    assert (r.sr, r.atf, r.collision, r.frames, r.steps) == (True, 3, False, 20, 3)
    assert r.tcr == pytest.approx(13 / 20)
    assert r.ade == pytest.approx(4.75)
    assert r.derr == pytest.approx(2.0)
    assert r.occ_rate == 0.0 and r.occ_streak_s == 0.0
    assert (r.suite, r.difficulty, r.policy) == ("seen-test", "Easy", "servo")


def check_b(r):
    assert r.valid
    assert (r.sr, r.atf, r.collision, r.frames, r.steps) == (False, 1, True, 12, 2)
    assert r.tcr == pytest.approx(9 / 20)
    assert r.occ_rate == pytest.approx(1 / 12) and r.occ_streak_s == pytest.approx(0.5)
    assert r.ade == pytest.approx(0.0) and r.derr == pytest.approx(0.0)
    assert (r.suite, r.difficulty, r.expert_occ_rate) == (
        "unseen-test",
        "Hard",
        pytest.approx(0.31),
    )


def by_id(evaluation):
    return {(r.episode_id, i): r for i, r in enumerate(evaluation.results)}


def test_interleaved_episodes_and_one_that_never_ended(tmp_path):
    # Receive times interleave (A every 0.5 s from 10 s, B offset by 0.25 s, C by 0.1 s);
    # the three run on separate clocks (t0 = 0, 500, 900 s), as separate sims would.
    msgs = episode_messages(ep_a())
    msgs += episode_messages(ep_b(t0=500.0), log_offset_s=10.25 - 500.0)
    never = SynthEpisode(
        "seen-test-0003", np.ones(14, bool), planned_frames=F, state=None, t0=900.0
    )
    msgs += episode_messages(never, log_offset_s=10.1 - 900.0)
    write_bag(tmp_path / "bag", msgs)
    ev = evaluate_bags([tmp_path / "bag"])
    assert ev.errors == []
    results = {r.episode_id: r for r in ev.results}
    assert set(results) == {"seen-test-0001", "unseen-test-0002", "seen-test-0003"}
    check_a(results["seen-test-0001"])
    check_b(results["unseen-test-0002"])
    c = results["seen-test-0003"]
    assert not c.valid and "never ended" in c.reason
    assert c.sr is None and c.atf is None


def test_sequential_episodes_on_a_restarting_clock_sqlite3(tmp_path):
    # The sim bridge restarts sim time at 0 every episode: stamps overlap, receive order
    # separates them. The same episode id flown twice is two results.
    msgs = episode_messages(ep_a(), log_offset_s=10.0)
    msgs += episode_messages(ep_b(), log_offset_s=30.0)
    msgs += episode_messages(ep_a(), log_offset_s=50.0)
    write_bag(tmp_path / "bag", msgs, storage="sqlite3")
    ev = evaluate_bags([tmp_path / "bag"])
    assert [r.episode_id for r in ev.results] == [
        "seen-test-0001",
        "unseen-test-0002",
        "seen-test-0001",
    ]
    check_a(ev.results[0])
    check_b(ev.results[1])
    check_a(ev.results[2])
    assert sum(ev.orphans.values()) == 0


def test_episode_split_over_segments_in_any_order(tmp_path):
    # One recorder-like output: each episode in its own folder, cut into segments every 4 s
    # of receive time; the latched expert path is written again at each segment start.
    out = tmp_path / "rec"
    for ep, offset in ((ep_a(), 10.0), (ep_b(), 30.0)):
        msgs = episode_messages(ep, log_offset_s=offset)
        path_msg = next(m for m in msgs if m[1] == TOPIC_PATH)
        start = msgs[0][0]
        segments: dict[int, list] = {}
        for m in msgs:
            segments.setdefault(int((m[0] - start) // 4_000_000_000), []).append(m)
        for i, seg in sorted(segments.items()):
            if i > 0:
                seg = [(seg[0][0], TOPIC_PATH, path_msg[2]), *seg]
            write_bag(out / ep.episode_id / f"seg-{i:04d}", seg)
    assert len(list(out.rglob("metadata.yaml"))) >= 5
    seg_dirs = sorted((p for p in out.rglob("seg-*") if p.is_dir()), reverse=True)
    for inputs in ([out], seg_dirs):
        ev = evaluate_bags(inputs)
        assert ev.errors == []
        results = {r.episode_id: r for r in ev.results}
        assert len(ev.results) == 2
        check_a(results["seen-test-0001"])
        check_b(results["unseen-test-0002"])


def test_out_of_order_receive_times(tmp_path):
    # Truth of each step received in reverse, the terminal status before the last frames.
    msgs = episode_messages(ep_a())
    shuffled = []
    for log, topic, msg in msgs:
        if topic == TOPIC_TRUTH:
            log = log + (4 - msg.frame % 5) * 100_000_000 - (msg.frame % 5) * 100_000_000
        if topic == TOPIC_STATUS and msg.state != 0:
            log -= 2_000_000_000
        shuffled.append((log, topic, msg))
    write_bag(tmp_path / "bag", shuffled)
    (r,) = evaluate_bags([tmp_path / "bag"]).results
    check_a(r)


def test_missing_topics_and_lost_frames_make_only_that_episode_invalid(tmp_path):
    no_path = [m for m in episode_messages(ep_a()) if m[1] != TOPIC_PATH]
    lost = [
        m for m in episode_messages(ep_a(episode_id="seen-test-0004"), log_offset_s=30.0)
        if not (m[1] == TOPIC_TRUTH and m[2].frame == 7)
    ]  # fmt: skip
    ok = episode_messages(ep_b(), log_offset_s=50.0)
    no_truth = [
        m
        for m in episode_messages(ep_a(episode_id="seen-test-0005"), log_offset_s=70.0)
        if m[1] != TOPIC_TRUTH
    ]
    write_bag(tmp_path / "bag", no_path + lost + ok + no_truth)
    results = evaluate_bags([tmp_path / "bag"]).results
    assert [r.valid for r in results] == [False, False, True, False]
    assert "expert path" in results[0].reason
    assert results[1].reason == "missing TargetTruth for 1 frame(s): 7"
    check_b(results[2])
    assert "no TargetTruth" in results[3].reason


def test_aborted_episode_is_scored_as_an_early_end(tmp_path):
    # Aborted after 12 frames, all visible: SR False, TCR 12/20, ATF = 2 executed steps.
    ep = SynthEpisode("seen-test-0006", np.ones(12, bool), planned_frames=F, steps=2, state=ABORTED)
    write_bag(tmp_path / "bag", episode_messages(ep))
    (r,) = evaluate_bags([tmp_path / "bag"]).results
    assert r.valid and r.sr is False and r.atf == 2 and r.tcr == pytest.approx(12 / 20)
    assert "aborted" in r.note


def test_contract_topic_with_a_foreign_type_is_reported(tmp_path):
    from cosfly_eval.bag_io import contract_typestore

    t = contract_typestore().types
    msgs = [m for m in episode_messages(ep_a()) if m[1] != TOPIC_TRUTH]
    msgs.append((msgs[-1][0] + 1, TOPIC_TRUTH, t["std_msgs/msg/String"](data="not a truth")))
    write_bag(tmp_path / "bag", msgs)
    ev = evaluate_bags([tmp_path / "bag"])
    assert any("has type std_msgs/msg/String" in e for e in ev.errors)
    assert not ev.results[0].valid and "no TargetTruth" in ev.results[0].reason


def test_images_can_be_read_or_skipped_with_the_same_result(tmp_path):
    write_bag(tmp_path / "bag", episode_messages(ep_a(images=True)))
    skipped = evaluate_bags([tmp_path / "bag"], skip_images=True).results
    read = evaluate_bags([tmp_path / "bag"], skip_images=False).results
    check_a(skipped[0])
    assert skipped[0].to_dict() == read[0].to_dict()


def test_live_evaluator_core_scores_on_end_and_drops_stale_runs():
    from cosfly_eval.evaluator import LiveEvaluator

    live = LiveEvaluator(grace_s=1.0, keep_s=60.0)
    msgs = sorted(episode_messages(ep_a()), key=lambda m: m[0])
    for log, topic, msg in msgs[:-1]:
        live.add(topic, msg, log)
    assert live.poll(msgs[-2][0]) == []  # no terminal status yet
    log, topic, msg = msgs[-1]
    live.add(topic, msg, log)
    ((result, _),) = live.poll(log)  # every frame is in: scored at once
    check_a(result)
    assert live.records == []
    never = SynthEpisode("seen-test-0003", np.ones(14, bool), planned_frames=F, state=None)
    for log, topic, msg in episode_messages(never, log_offset_s=100.0):
        live.add(topic, msg, log)
    last = max(r.log_ns for r in live.records)
    assert live.poll(last + 10**9) == []
    ((stale, _),) = live.poll(last + 61 * 10**9)
    assert not stale.valid and "never ended" in stale.reason
    assert live.records == []


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_unknown_message_types_in_the_bag_are_passed_by(tmp_path, storage):
    from cosfly_eval.bag_io import contract_type_texts
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    ts.register(get_types_from_msg("int32 a\nstring b\n", "foo_msgs/msg/Bar"))
    for msgtype, text in contract_type_texts().items():
        ts.register(get_types_from_msg(text, msgtype))
    plugin = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}[storage]
    with Writer(tmp_path / "bag", version=9, storage_plugin=plugin) as w:
        foo = w.add_connection("/foo", "foo_msgs/msg/Bar", typestore=ts)
        w.write(
            foo, 5, ts.serialize_cdr(ts.types["foo_msgs/msg/Bar"](a=1, b="x"), "foo_msgs/msg/Bar")
        )
        conns = {}
        for log, topic, msg in sorted(episode_messages(ep_a()), key=lambda m: m[0]):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msg.__msgtype__, typestore=ts)
            w.write(conns[topic], log, ts.serialize_cdr(msg, msg.__msgtype__))
    ev = evaluate_bags([tmp_path / "bag"])
    assert ev.errors == []
    check_a(ev.results[0])


def test_latched_path_received_before_the_previous_episode_ended(tmp_path):
    # Back to back on a restarting clock; B's expert path (B starts 40 m away) reaches the
    # recorder before A's terminal status. Each run still gets its own path.
    b_expert = np.tile([40.0, 0.0, 20.0], (F, 1))
    b_expert[0] = [43.0, 4.0, 20.0]
    b = ep_a(
        episode_id="seen-test-0007", uav_xyz=np.tile([43.0, 4.0, 20.0], (F, 1)), expert_xyz=b_expert
    )
    msgs = episode_messages(ep_a(), log_offset_s=10.0)
    b_msgs = episode_messages(b, log_offset_s=20.0)
    a_end = max(m[0] for m in msgs)
    b_msgs = [(a_end - 1_000_000 if t == TOPIC_PATH else log, t, m) for log, t, m in b_msgs]
    write_bag(tmp_path / "bag", msgs + b_msgs)
    ra, rb = evaluate_bags([tmp_path / "bag"]).results
    check_a(ra)
    check_a(rb)  # ADE 4.75 against its own path (about 45 m against A's)


def test_last_frame_received_after_the_next_episode_started(tmp_path):
    # Restarting clock. A's last truth and pose reach the recorder 0.3 s late, after B's
    # start status (the status topic was faster) but, as topics are delivered in order,
    # before B's own first frame. They still belong to A.
    msgs = episode_messages(ep_a(), log_offset_s=10.0)
    late = []
    for log, t, m in msgs:
        if t in (TOPIC_TRUTH, "/cosfly/uav/pose") and (
            m.header.stamp.sec,
            m.header.stamp.nanosec,
        ) == (9, 500_000_000):
            log += 300_000_000
        late.append((log, t, m))
    a_last = max(m[0] for m in late)
    b = episode_messages(ep_a(episode_id="seen-test-0008"), log_offset_s=a_last / 1e9 + 0.0005)
    assert (
        min(m[0] for m in b if m[1] == TOPIC_STATUS)
        < a_last
        < min(m[0] for m in b if m[1] == TOPIC_TRUTH)
    )
    write_bag(tmp_path / "bag", late + b)
    ra, rb = evaluate_bags([tmp_path / "bag"]).results
    check_a(ra)
    check_a(rb)


def test_live_core_with_one_topic_lagging_far_behind():
    # A busy subscriber: the callbacks take one message per topic in turn, so the short
    # status topic runs far ahead of truth and pose (B's statuses come in while A's frames
    # are still arriving). Per-topic order keeps the runs apart.
    import collections

    from cosfly_eval.evaluator import LiveEvaluator

    b = ep_b(
        episode_id="seen-test-0002",
        suite="seen-test",
        difficulty="Easy",
        occ_rate=0.0,
        map_family="downtown",
    )
    msgs = sorted(
        episode_messages(ep_a()) + episode_messages(b, log_offset_s=30.0), key=lambda m: m[0]
    )
    queues: dict[str, collections.deque] = {}
    for _, topic, msg in msgs:
        queues.setdefault(topic, collections.deque()).append(msg)
    live = LiveEvaluator(grace_s=0.5)
    now, scored = 0, []
    while any(queues.values()):
        for q in queues.items():
            if q[1]:
                now += 1_000_000
                live.add(q[0], q[1].popleft(), now)
        scored += live.poll(now)
    scored += live.poll(now + 10**9)
    ra, rb = (r for r, _ in scored)
    check_a(ra)
    assert (rb.episode_id, rb.valid, rb.atf, rb.frames) == ("seen-test-0002", True, 1, 12)


def test_recordings_made_at_the_same_time_do_not_mix(tmp_path):
    # scripts/benchmark --workers: two node graphs record at once, on the same clocks.
    write_bag(tmp_path / "bags" / "worker-0" / "rec-a" / "seen-test-0001" / "seg-0000",
              episode_messages(ep_a()))  # fmt: skip
    write_bag(tmp_path / "bags" / "worker-1" / "rec-b" / "unseen-test-0002" / "seg-0000",
              episode_messages(ep_b()))  # fmt: skip
    ev = evaluate_bags([tmp_path / "bags"])
    results = {r.episode_id: r for r in ev.results}
    assert len(ev.results) == 2 and ev.errors == []
    check_a(results["seen-test-0001"])
    check_b(results["unseen-test-0002"])


def test_an_episode_flown_again_is_reported_once_valid_recording_first(tmp_path):
    # A resumed benchmark re-flies an episode whose first recording lost a frame.
    lost = [m for m in episode_messages(ep_a()) if not (m[1] == TOPIC_TRUTH and m[2].frame == 7)]
    write_bag(tmp_path / "rec-1" / "seen-test-0001" / "seg-0000", lost)
    write_bag(tmp_path / "rec-2" / "seen-test-0001" / "seg-0000",
              episode_messages(ep_a(), log_offset_s=100.0))  # fmt: skip
    write_bag(tmp_path / "rec-3" / "seen-test-0001" / "seg-0000", lost)
    (r,) = evaluate_bags([tmp_path]).results
    check_a(r)
