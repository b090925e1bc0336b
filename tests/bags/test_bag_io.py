"""Contract types through real rosbag2 files (rosbags writer, rosbags and mcap readers)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import rclpy.serialization as rclpy_serialization
from bag_samples import assert_same_fields

from cosfly_eval import bag_io


def _write_samples(path, storage, samples, repeats=3):
    with bag_io.BagWriter(path, storage=storage) as writer:
        for i in range(repeats):
            for k, (msgtype, msg) in enumerate(samples.items()):
                topic = "/test/" + msgtype.split("/")[-1].lower()
                writer.write(
                    topic,
                    msgtype,
                    1_000_000_000 * (i + 1) + k,
                    rclpy_serialization.serialize_message(msg),
                )
    return path


def test_typestore_matches_installed_type_hashes():
    """Types come from the installed .msg/.srv files; their RIHS01 hashes match the ones
    rosidl generated into the same share folder."""
    share = bag_io.cosfly_msgs_share()
    typestore = bag_io.contract_typestore()
    hashes = {}
    for j in list((share / "msg").glob("*.json")) + list((share / "srv").glob("*.json")):
        for entry in json.loads(j.read_text())["type_hashes"]:
            hashes[entry["type_name"]] = entry["hash_string"]
    texts = bag_io.contract_type_texts()
    assert len(texts) == 6
    for msgtype in texts:
        assert typestore.hash_rihs01(msgtype) == hashes[msgtype], msgtype


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_every_contract_type_round_trips(tmp_path, samples, storage):
    bag = _write_samples(tmp_path / "bag", storage, samples)
    assert bag_io.find_bags(tmp_path) == [bag]
    info = bag_io.bag_info(bag)
    assert info["storage"] == storage and info["message_count"] == 3 * len(samples)
    by_type: dict[str, list] = {}
    for m in bag_io.iter_messages(bag):
        by_type.setdefault(m.msgtype, []).append(m)
    assert set(by_type) == set(samples)
    typestore = bag_io.contract_typestore()
    for msgtype, msgs in by_type.items():
        assert len(msgs) == 3
        want = samples[msgtype]
        for m in msgs:
            assert_same_fields(want, m.msg, msgtype)
            # rclpy reads the stored bytes back to an equal message, and what rosbags
            # serialises from the decoded message reads back in rclpy as the same message
            # (bytes may differ only in CDR padding).
            assert rclpy_serialization.deserialize_message(m.rawdata, type(want)) == want
            again = bytes(typestore.serialize_cdr(m.msg, msgtype))
            assert rclpy_serialization.deserialize_message(again, type(want)) == want
        assert [m.timestamp for m in msgs] == sorted(m.timestamp for m in msgs)


def test_official_mcap_reader_decodes_our_bag(tmp_path, samples):
    """The Foxglove stack (mcap + mcap_ros2 decoder) reads what we write, custom types too."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    bag = _write_samples(tmp_path / "bag", "mcap", samples, repeats=1)
    (mcap_file,) = bag.glob("*.mcap")
    seen = {}
    with open(mcap_file, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == len(samples)
        for schema, channel, _message, decoded in reader.iter_decoded_messages():
            seen[schema.name] = decoded
            assert channel.message_encoding == "cdr"
    assert set(seen) == set(samples)
    for msgtype, decoded in seen.items():
        assert_same_fields(samples[msgtype], decoded, msgtype)


def _image(seed: int = 0):
    from sensor_msgs.msg import Image

    rng = np.random.default_rng(seed)
    pixels = rng.integers(0, 255, (360, 640, 3), dtype=np.uint8)
    img = Image(height=360, width=640, encoding="rgb8", step=640 * 3)
    img.data = pixels.tobytes()
    return img, pixels


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_skip_images_and_topic_filter(tmp_path, samples, storage):
    from geometry_msgs.msg import PoseStamped

    img, pixels = _image()
    with bag_io.BagWriter(tmp_path / "bag", storage=storage) as writer:
        for i in range(4):
            writer.write(
                "/cam", "sensor_msgs/msg/Image", 10 * i, rclpy_serialization.serialize_message(img)
            )
            pose = PoseStamped()
            pose.pose.position.x = float(i)
            writer.write(
                "/pose",
                "geometry_msgs/msg/PoseStamped",
                10 * i + 1,
                rclpy_serialization.serialize_message(pose),
            )
    all_msgs = list(bag_io.iter_messages(tmp_path / "bag"))
    assert [m.topic for m in all_msgs] == ["/cam", "/pose"] * 4
    np.testing.assert_array_equal(all_msgs[0].msg.data.reshape(360, 640, 3), pixels)
    no_images = list(bag_io.iter_messages(tmp_path / "bag", skip_images=True))
    assert [m.msg.pose.position.x for m in no_images] == [0.0, 1.0, 2.0, 3.0]
    assert [m.topic for m in bag_io.iter_messages(tmp_path, topics=["/cam"])] == ["/cam"] * 4


def test_segments_merge_in_time_order_and_repeats_collapse(tmp_path, samples):
    status = rclpy_serialization.serialize_message(samples["cosfly_msgs/msg/EpisodeStatus"])
    wp = rclpy_serialization.serialize_message(samples["cosfly_msgs/msg/WaypointDelta"])
    for seg in range(3):
        with bag_io.BagWriter(
            tmp_path / "ep" / f"seg-{seg:04d}", storage="mcap" if seg != 1 else "sqlite3"
        ) as w:
            w.write(
                "/latched", "cosfly_msgs/msg/EpisodeStatus", 5, status
            )  # repeated in every segment
            for i in range(3):
                w.write("/wp", "cosfly_msgs/msg/WaypointDelta", 100 * seg + 10 + i, wp)
    msgs = list(bag_io.iter_messages(tmp_path))
    assert [m.topic for m in msgs].count("/latched") == 1
    assert [m.timestamp for m in msgs] == [5] + [
        100 * s + 10 + i for s in range(3) for i in range(3)
    ]


def test_bad_input_names_the_file(tmp_path):
    with pytest.raises(bag_io.BagError, match="no such"):
        list(bag_io.iter_messages(tmp_path / "missing"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(bag_io.BagError, match="no closed rosbag2"):
        list(bag_io.iter_messages(tmp_path / "empty"))
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "metadata.yaml").write_text("rosbag2_bagfile_information: {version: 9}\n")
    with pytest.raises(bag_io.BagError, match="broken"):
        list(bag_io.iter_messages(broken))
    with pytest.raises(bag_io.BagError, match="storage"):
        bag_io.BagWriter(tmp_path / "x", storage="rosbag1")


def test_rclpy_rosbags_conversion(samples):
    for msgtype, ros_msg in samples.items():
        as_rosbags = bag_io.from_rclpy(ros_msg)
        assert as_rosbags.__msgtype__ == msgtype
        assert_same_fields(ros_msg, as_rosbags, msgtype)
        assert bag_io.to_rclpy(as_rosbags, type(ros_msg)) == ros_msg


def test_reads_an_mcap_from_another_writer(tmp_path):
    """A bag written by the official mcap_ros2 writer (its own CDR encoder, no rosbag2
    metadata.yaml) is found, read and decoded."""
    from mcap_ros2.writer import Writer

    msgdef, _ = bag_io.contract_typestore().generate_msgdef(
        "cosfly_msgs/msg/TargetTruth", ros_version=2
    )
    folder = tmp_path / "foreign"
    folder.mkdir()
    with open(folder / "truth.mcap", "wb") as f:
        writer = Writer(f)
        schema = writer.register_msgdef("cosfly_msgs/msg/TargetTruth", msgdef)
        for i in range(4):
            pose = {
                "position": {"x": float(i), "y": 2.0, "z": 3.0},
                "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
            }
            msg = {
                "header": {"stamp": {"sec": i, "nanosec": 7}, "frame_id": "map"},
                "frame": i,
                "visible": i % 2 == 0,
                "in_view": True,
                "vis_frac": 0.75,
                "distance": 20.5,
                "bbox": [1.0, 2.0, 3.0, 4.0],
                "pose": pose,
            }
            writer.write_message("/cosfly/target/truth", schema, msg, log_time=1000 * (i + 1))
        writer.finish()
    assert bag_io.find_bags(tmp_path) == [folder / "truth.mcap"]
    assert bag_io.find_unclosed(tmp_path) == []
    msgs = list(bag_io.iter_messages(tmp_path))
    assert [m.msg.frame for m in msgs] == [0, 1, 2, 3]
    assert [m.msg.visible for m in msgs] == [True, False, True, False]
    assert [bag_io.stamp_ns(m.msg) for m in msgs] == [i * 1_000_000_000 + 7 for i in range(4)]
    assert msgs[3].msg.pose.position.x == 3.0 and list(msgs[0].msg.bbox) == [1.0, 2.0, 3.0, 4.0]
