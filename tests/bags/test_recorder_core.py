"""The recorder core without ROS: segmentation rules, latched repeats, JPEG, manifest."""

from __future__ import annotations

import json

import numpy as np
import pytest
from cosfly_eval.recorder import IMAGE_TOPIC, JPEG_TOPIC, STATUS_TOPIC, Recorder, RecorderConfig

from cosfly_eval import bag_io

TS = bag_io.contract_typestore()
T = TS.types


class FakeClock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def status(episode_id: str, state: int = 0, frame: int = 0) -> bytes:
    header = T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=frame, nanosec=0), frame_id="map"
    )
    msg = T["cosfly_msgs/msg/EpisodeStatus"](
        header=header,
        episode_id=episode_id,
        suite="seen-test",
        map_family="grid",
        map_seed=1,
        difficulty="Easy",
        occ_rate=0.0,
        planned_frames=10,
        frame=frame,
        step=0,
        state=state,
    )
    return bytes(TS.serialize_cdr(msg, msg.__msgtype__))


def string(text: str) -> bytes:
    msg = T["std_msgs/msg/String"](data=text)
    return bytes(TS.serialize_cdr(msg, msg.__msgtype__))


def image(
    pixels: np.ndarray, encoding: str = "rgb8", step: int | None = None, width: int | None = None
) -> bytes:
    h, w = pixels.shape[0], width or pixels.shape[1]
    header = T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=5), frame_id="uav/camera_optical"
    )
    msg = T["sensor_msgs/msg/Image"](
        header=header,
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=0,
        step=step if step is not None else pixels.strides[0],
        data=pixels.reshape(-1).copy(),
    )
    return bytes(TS.serialize_cdr(msg, msg.__msgtype__))


def make(tmp_path, clock, **kw) -> Recorder:
    cfg = dict(
        output=str(tmp_path / "out"), segment_seconds=10.0, flush_seconds=1.0, end_grace_seconds=0.5
    )
    cfg.update(kw)
    return Recorder(RecorderConfig(**cfg), clock=clock)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_segments_follow_episodes_and_time(tmp_path, storage):
    clock = FakeClock()
    rec = make(tmp_path, clock, storage=storage)
    ts = iter(range(1, 10_000))
    rec.handle(
        "/cosfly/task/prompt", string("follow the person in red"), next(ts)
    )  # before any episode
    clock.now += 1.0
    rec.tick()  # held longer than start_lookback_seconds: goes to run/
    rec.handle(STATUS_TOPIC, status("ep-a"), next(ts))
    for i in range(25):  # 25 s of episode a: rotates at 10 s and 20 s
        rec.handle("/cosfly/task/prompt", string(f"p{i % 2}"), next(ts)) if i in (3, 4) else None
        rec.handle(STATUS_TOPIC, status("ep-a", frame=i), next(ts))
        clock.now += 1.0
    rec.handle(STATUS_TOPIC, status("ep-a", state=1, frame=25), next(ts))  # DONE
    clock.now += 0.2
    rec.handle(
        STATUS_TOPIC.replace("status", "late"), string("x"), next(ts), msgtype="std_msgs/msg/String"
    )
    clock.now += 0.4
    rec.tick()  # grace over: episode a closed
    rec.handle("/cosfly/task/prompt", string("between"), next(ts))  # just before b's first status
    clock.now += 0.3
    rec.handle(STATUS_TOPIC, status("ep/b:1"), next(ts))
    rec.close()
    out = tmp_path / "out"
    names = [str(p.relative_to(out)) for p in rec.closed_segments]
    assert names == [
        "run/seg-0000",
        "ep-a/seg-0000",
        "ep-a/seg-0001",
        "ep-a/seg-0002",
        "ep_b_1/seg-0000",
    ]
    assert bag_io.find_unclosed(out) == []
    manifest = [json.loads(line) for line in (out / "segments.jsonl").read_text().splitlines()]
    assert [m["path"] for m in manifest] == names
    by_path = {m["path"]: m for m in manifest}
    # The message that came 0.2 s after DONE stays with episode a (the grace rule).
    assert by_path["ep-a/seg-0002"]["topics"].get("/cosfly/episode/late") == 1
    # Each segment starts with the latest prompt (latched topics repeat).
    first_prompt = {
        str(b.relative_to(out)): next(
            m.msg.data for m in bag_io.iter_messages(b) if m.topic == "/cosfly/task/prompt"
        )
        for b in rec.closed_segments
    }
    assert first_prompt["ep-a/seg-0000"] == "follow the person in red"
    assert first_prompt["ep-a/seg-0001"] == "p0"  # the latest before the rotation
    assert first_prompt["ep_b_1/seg-0000"] == "between"
    # Reading all segments together yields every recorded message once.
    all_msgs = list(bag_io.iter_messages(out))
    statuses = [m for m in all_msgs if m.topic == STATUS_TOPIC]
    assert len(statuses) == 1 + 25 + 1 + 1
    assert [m.msg.data for m in all_msgs if m.topic == "/cosfly/task/prompt"] == [
        "follow the person in red",
        "p1",
        "p0",
        "between",
    ]


def test_a_new_episode_id_closes_the_running_one(tmp_path):
    clock = FakeClock()
    rec = make(tmp_path, clock)
    rec.handle(STATUS_TOPIC, status("a"), 1)
    rec.handle(STATUS_TOPIC, status("b"), 2)  # a never ended (e.g. the bridge restarted)
    rec.handle(STATUS_TOPIC, status("b", state=3), 3)  # ABORTED
    rec.handle(STATUS_TOPIC, status("b"), 4)  # same id again, during the grace: a re-run
    rec.close()
    assert [str(p.relative_to(tmp_path / "out")) for p in rec.closed_segments] == [
        "a/seg-0000",
        "b/seg-0000",
        "b/seg-0001",
    ]


def test_jpeg_mode_writes_decodable_compressed_images(tmp_path):
    import cv2

    clock = FakeClock()
    rec = make(tmp_path, clock, image_format="jpeg", jpeg_quality=95)
    yy, xx = np.mgrid[0:360, 0:640]
    pixels = np.stack([xx * 255 // 639, yy * 255 // 359, np.full_like(xx, 128)], axis=-1).astype(
        np.uint8
    )
    rec.handle(IMAGE_TOPIC, image(pixels), 1)
    padded = np.zeros((360, 640 * 3 + 64), np.uint8)  # rows with padding (step > width * 3)
    padded[:, : 640 * 3] = pixels[..., ::-1].reshape(360, -1)
    rec.handle(IMAGE_TOPIC, image(padded, encoding="bgr8", step=640 * 3 + 64, width=640), 2)
    rec.handle(
        IMAGE_TOPIC, image(np.zeros((4, 4, 2), np.uint8), encoding="yuv422"), 3
    )  # cannot encode
    rec.close()
    msgs = list(bag_io.iter_messages(tmp_path / "out"))
    assert [m.topic for m in msgs] == [JPEG_TOPIC, JPEG_TOPIC, IMAGE_TOPIC]  # the bad one kept raw
    for m in msgs[:2]:
        assert m.msg.format == "jpeg" and m.msg.header.stamp.nanosec == 5
        bgr = cv2.imdecode(np.asarray(m.msg.data, np.uint8), cv2.IMREAD_COLOR)
        assert bgr.shape == (360, 640, 3)
        assert np.abs(bgr[..., ::-1].astype(int) - pixels).mean() < 3.0
    assert msgs[2].msg.encoding == "yuv422"


def test_bad_config_is_refused(tmp_path):
    for bad in (
        dict(storage="bag"),
        dict(image_format="png"),
        dict(segment_seconds=0),
        dict(flush_seconds=float("nan")),
    ):
        with pytest.raises(ValueError):
            RecorderConfig(output=str(tmp_path), **bad).validate()


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_flushed_data_of_an_abandoned_segment_is_recovered(tmp_path, storage):
    """In-process stand-in for a kill: the writer is never closed; the node test kills a
    real process."""
    from cosfly_eval.recovery import recover

    clock = FakeClock()
    rec = make(tmp_path, clock, storage=storage, flush_seconds=0.5)
    pixels = np.random.default_rng(0).integers(0, 255, (360, 640, 3), dtype=np.uint8)
    rec.handle(STATUS_TOPIC, status("a"), 1)
    for i in range(6):
        rec.handle(IMAGE_TOPIC, image(pixels), 10 + i)
        clock.now += 0.3
    rec.tick()  # flushes the first 6 images (+ status)
    for i in range(3):
        rec.handle("/cosfly/task/prompt", string(f"after flush {i}"), 100 + i)  # not flushed
    seg = rec.segment.path
    assert bag_io.find_unclosed(tmp_path / "out") == [seg]
    report = recover(seg)
    assert report.messages == 7 and report.topics == {STATUS_TOPIC: 1, IMAGE_TOPIC: 6}
    msgs = list(bag_io.iter_messages(seg))
    assert [m.timestamp for m in msgs] == [1] + [10 + i for i in range(6)]
    np.testing.assert_array_equal(msgs[-1].msg.data.reshape(360, 640, 3), pixels)
    assert (seg.parent / (seg.name + ".unclosed")).is_dir()
    assert bag_io.find_unclosed(tmp_path / "out") == []


def test_reorder_buffer_releases_in_source_order_after_the_delay():
    from cosfly_eval.recorder import ReorderBuffer

    clock = FakeClock()
    buf = ReorderBuffer(0.2, clock=clock)
    buf.push(300, ("truth", 3))  # taken first by the executor, published last
    buf.push(100, ("status", 1))
    clock.now += 0.1
    buf.push(200, ("image", 2))
    assert buf.pop_ready() == []  # nothing held long enough yet
    clock.now += 0.15
    # the oldest two by source time are due; "image" (received 0.15 s ago) holds "truth" back
    assert buf.pop_ready() == [("status", 1)]
    clock.now += 0.1
    assert buf.pop_ready() == [("image", 2), ("truth", 3)]
    buf.push(5, ("late", 0))
    assert len(buf) == 1 and buf.drain() == [("late", 0)] and len(buf) == 0


def test_recorder_segments_open_in_the_official_mcap_reader(tmp_path):
    """Flushed (many-chunk) recorder segments decode with mcap + mcap_ros2 (Foxglove's stack)."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    clock = FakeClock()
    rec = make(tmp_path, clock, flush_seconds=0.1, image_format="jpeg")
    pixels = np.full((360, 640, 3), 90, np.uint8)
    rec.handle(STATUS_TOPIC, status("a"), 1)
    for i in range(5):
        rec.handle(IMAGE_TOPIC, image(pixels), 10 + i)
        rec.handle("/cosfly/task/prompt", string(f"p{i}"), 20 + i)
        clock.now += 0.2  # a flush (chunk) between every pair of messages
    rec.close()
    (mcap_file,) = (tmp_path / "out" / "a" / "seg-0000").glob("*.mcap")
    with open(mcap_file, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert len(reader.get_summary().chunk_indexes) >= 5
        decoded = [(c.topic, m) for _s, c, _r, m in reader.iter_decoded_messages()]
    assert [t for t, _ in decoded].count(JPEG_TOPIC) == 5
    assert [m.data for t, m in decoded if t == "/cosfly/task/prompt"] == [f"p{i}" for i in range(5)]
    assert next(m for t, m in decoded if t == JPEG_TOPIC).format == "jpeg"
