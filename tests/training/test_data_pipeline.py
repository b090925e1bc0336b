"""Data generation: records, samples, statistics, stored-vs-live frames, the CoT teacher,
and bad input (corrupt / missing images, malformed JSONL lines)."""

from __future__ import annotations

import json
import math

import numpy as np
import pybullet as pb
import pytest
import torch
from cosfly_policy.models.cosfly_vla.configuration import CosFlyVLAConfig
from cosfly_policy.models.cosfly_vla.processing import process_window
from cosfly_policy.training import spatial_qa
from cosfly_policy.training.datagen import frame_info, generate_trajectories
from cosfly_policy.training.dataset import DataError, SampleDataset, read_jsonl, sample_window
from cosfly_policy.training.records import TrajectoryRecord, list_records
from cosfly_policy.training.teacher import write_trace

torch.set_num_threads(1)


def test_records_hold_frames_truth_rays_clearance_and_chunks(data_root, specs):
    dirs = list_records(data_root)
    assert [d.name for d in dirs] == sorted(s.episode_id for s in specs)
    rec = TrajectoryRecord.load(dirs[0])
    assert len(rec.frames) == specs[0].planned_frames
    assert len(rec.expert_chunks) == specs[0].planned_frames // 5 - 1
    assert np.asarray(rec.expert_chunks).shape[1:] == (8, 4)
    assert all((dirs[0] / f.image).is_file() for f in rec.frames)
    assert all(
        len(f.rays) == 5 and {"blocked", "blocker_name"} <= set(f.rays[0]) for f in rec.frames
    )
    clear = rec.clearance()
    assert np.all((clear >= 0) | np.isinf(clear)) and np.isfinite(clear).any()
    counted = [f.frame for f in rec.frames if f.pedestrians_in_view >= 0]
    assert counted == list(range(4, len(rec.frames), 5))  # last frame of every step
    # The expert executed the first delta of each recorded chunk: the pose moved by it.
    poses = rec.poses()
    assert np.linalg.norm(poses[9, :2] - poses[4, :2]) > 0.05


def test_samples_and_stats(data_root):
    rows, report = read_jsonl(data_root / "samples" / "sft.jsonl", "track")
    assert rows and not report.problems
    row = rows[0].row
    assert set(row) == {"images", "messages", "task", "source", "extra"}
    assert len(row["images"]) == 5 and row["messages"][1]["content"].startswith("<answer>")
    assert np.asarray(row["extra"]["chunk"]).shape == (8, 4)
    cot, _ = read_jsonl(data_root / "samples" / "cot.jsonl", "cot")
    assert cot and cot[0].row["messages"][1]["content"].startswith("<think>")
    cpt, _ = read_jsonl(data_root / "samples" / "cpt.jsonl", "cpt")
    assert len({s.row["task"] for s in cpt}) >= 5
    stats = json.loads((data_root / "stats.json").read_text())
    assert stats["clean_trajectories"] == 2 and stats["sft_samples"] == len(rows)
    md = (data_root / "stats.md").read_text()
    assert "| Phase | Scale | Data / split role |" in md and "Long-occ mining" in md


def test_generation_resumes_by_skipping_finished_trajectories(data_root, specs):
    summary = generate_trajectories(specs, data_root, workers=2, progress=False)
    assert summary["skipped_done"] == 2 and summary["generated"] == 0


def test_cli_data_stage_resumes_and_writes_statistics(data_copy, specs):
    from cosfly_policy.training import cli
    from cosfly_sim.suites import SUITE_VERSION, Suite

    suite = data_copy / "suite.json"
    Suite("train-mini", SUITE_VERSION, list(specs)).save(suite)
    (data_copy / "stats.json").unlink()
    assert cli.main(["data", "--data", str(data_copy), "--set", f"suite={suite}", "--quiet"]) == 0
    stats = json.loads((data_copy / "stats.json").read_text())
    assert stats["generation"]["skipped_done"] == 2 and stats["clean_trajectories"] == 2
    with pytest.raises(SystemExit, match="no-such-suite"):
        cli.main(["data", "--data", str(data_copy), "--set", "suite=no-such-suite", "--quiet"])


def test_stored_frame_gives_the_same_model_tensors_as_the_live_frame(data_root, sim_env, specs):
    live = sim_env.reset(specs[0])  # frames 0..4, rendered now, never stored
    rows, _ = read_jsonl(data_root / "samples" / "cpt.jsonl", "cpt")
    first = next(
        s
        for s in rows
        if s.row["extra"]["end_frame"] == 4 and specs[0].episode_id in s.row["images"][0]
    )
    stored = sample_window(data_root, first)
    assert np.array_equal(stored.frames, np.stack([f.image for f in live]))
    # The stored state is the live state, bit for bit (no rounding on the way to JSONL).
    assert np.array_equal(stored.poses, np.stack([f.uav_pose for f in live]))
    assert np.array_equal(stored.boxes, np.stack([f.truth.bbox for f in live[:-1]]))
    live_window = sample_window(data_root, first, [f.image for f in live])
    cfg = CosFlyVLAConfig()
    a, b = process_window(stored, cfg.processing), process_window(live_window, cfg.processing)
    for name in ("frames", "crop", "crop_box", "state"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name


def _occluded_frame(env, spec):
    """Put the UAV behind the building nearest the target, so the real ray test hits it."""
    env.reset(spec)
    target = np.asarray(env.target.pose[:2])
    buildings = []
    for body, info in env.world.scene.bodies.items():
        if info.kind != "building":
            continue
        lo, hi = (np.asarray(v) for v in pb.getAABB(body, physicsClientId=env.client))
        centre = (lo[:2] + hi[:2]) / 2
        buildings.append((float(np.linalg.norm(centre - target)), body, info.name, lo, hi, centre))
    _, body, name, lo, hi, centre = min(buildings, key=lambda b: b[0])
    away = (centre - target) / np.linalg.norm(centre - target)
    radius = float(np.linalg.norm(hi[:2] - lo[:2])) / 2
    xy = centre + away * (radius + 4.0)
    z = float(max(3.0, (lo[2] + hi[2]) / 2))
    yaw = math.atan2(-away[1], -away[0])
    pose = np.array([xy[0], xy[1], z, yaw])
    return env.render_at(pose, 2.5), name


def test_cot_trace_names_the_occluder_the_ray_test_reported(sim_env, specs):
    rec, building = _occluded_frame(sim_env, specs[0])
    blocked = [r for r in rec.truth.rays if r.blocked]
    assert blocked and {r.blocker_name for r in blocked} == {building}
    frames = [frame_info(rec)] * 5
    trace = write_trace(frames, 4, np.zeros((8, 4)))
    assert f"blocked by {building}" in trace
    assert "last seen" in trace or "not been visible" in trace
    _, answer = spatial_qa.ask("occlusion", frames[4], "the target", "downtown")
    assert building in answer and answer.startswith("yes")


def test_corrupt_and_missing_images_are_skipped_and_counted_with_file_and_line(data_copy):
    path = data_copy / "samples" / "sft.jsonl"
    rows, _ = read_jsonl(path, "track")
    corrupt = data_copy / rows[0].row["images"][-1]
    corrupt.write_bytes(b"\x89PNG\r\n\x1a\n not really a png")
    missing = data_copy / rows[-1].row["images"][-1]
    missing.unlink()
    data = SampleDataset(data_copy, [path], "track", CosFlyVLAConfig.tiny())
    batch = data.load(range(len(data)))
    assert batch is not None
    bad = {i for i, s in enumerate(data.samples) if str(corrupt.relative_to(data_copy)) in s.row["images"]
           or str(missing.relative_to(data_copy)) in s.row["images"]}  # fmt: skip
    assert len(batch[2]) == len(data) - len(bad)
    assert data.skipped["bad_image"] == len(bad)
    assert any(p.startswith(f"{path}:1: ") and "corrupt image file" in p and str(corrupt) in p
               for p in data.problems)  # fmt: skip
    assert any("missing image file" in p and str(missing) in p for p in data.problems)
    strict = SampleDataset(data_copy, [path], "track", CosFlyVLAConfig.tiny(), strict=True)
    with pytest.raises(DataError, match=rf"{path}:1: .*corrupt image file"):
        strict.load([0])


def test_malformed_jsonl_lines_are_reported_with_file_and_line(data_copy):
    path = data_copy / "samples" / "sft.jsonl"
    lines = path.read_text().splitlines()
    broken = json.loads(lines[1])
    del broken["extra"]["chunk"]
    lines[1] = json.dumps(broken)
    lines.insert(2, '{"images": [truncated')
    path.write_text("\n".join(lines) + "\n")
    rows, report = read_jsonl(path, "track")
    assert len(rows) == len(lines) - 2
    assert report.problems == [f"{path}:2: extra.chunk: missing",
                               f"{path}:3: malformed JSON (Expecting value at column 13)"]  # fmt: skip
    with pytest.raises(DataError, match=rf"{path}:2: extra.chunk"):
        read_jsonl(path, "track", strict=True)
    with pytest.raises(DataError, match="no usable track samples"):
        SampleDataset(data_copy, [path], "track", CosFlyVLAConfig.tiny(), sources=("nothing",))


def test_predicted_history_form_repeats_the_previous_decision_truth(data_root):
    rows, _ = read_jsonl(data_root / "samples" / "sft.jsonl", "track")
    sample = next(s for s in rows if s.row["extra"]["end_frame"] >= 9)
    extra = sample.row["extra"]
    record = TrajectoryRecord.load(data_root / "trajectories" / extra["trajectory_id"])
    prev = record.frames[extra["end_frame"] - 5]
    window = sample_window(data_root, sample, predicted=True)
    assert np.array_equal(window.boxes, np.tile(np.float32(prev.bbox), (4, 1)))
    assert window.visible.tolist() == [prev.visible] * 4
    data = SampleDataset(data_root, [data_root / "samples" / "sft.jsonl"], "track",
                         CosFlyVLAConfig.tiny(), predicted_history_p=0.5, seed=1)  # fmt: skip
    assert 0 < data.predicted.sum() < len(data)
