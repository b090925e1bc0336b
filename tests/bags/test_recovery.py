"""Recovery of unclosed segments cut at any byte, and the cosfly-bag CLI."""

from __future__ import annotations

import json
import shutil

import pytest
from cosfly_eval.bag_cli import main as bag_cli
from cosfly_eval.recovery import RecoveryError, recover

from cosfly_eval import bag_io

TS = bag_io.contract_typestore()


def _wp(i: int) -> bytes:
    T = TS.types
    header = T["std_msgs/msg/Header"](
        stamp=T["builtin_interfaces/msg/Time"](sec=i, nanosec=0), frame_id="map"
    )
    msg = T["cosfly_msgs/msg/WaypointDelta"](
        header=header, dx=float(i), dy=0.5, dz=-0.25, dyaw=0.125
    )
    return bytes(TS.serialize_cdr(msg, msg.__msgtype__))


def _abandoned(path, storage: str, n: int = 60, flush_every: int = 10, big: bool = False):
    """A segment whose writer flushed every ``flush_every`` messages and then 'died'."""
    writer = bag_io.BagWriter(path, storage=storage)
    for i in range(n):
        writer.write("/cosfly/cmd/waypoint", "cosfly_msgs/msg/WaypointDelta", 1000 + i, _wp(i))
        if big:
            writer.write(
                "/blob",
                "std_msgs/msg/String",
                1000 + i,
                bytes(
                    TS.serialize_cdr(
                        TS.types["std_msgs/msg/String"](data="x" * 200_000), "std_msgs/msg/String"
                    )
                ),
            )
        if (i + 1) % flush_every == 0:
            writer.flush()
    return writer  # never closed


def test_mcap_cut_at_any_byte_recovers_a_prefix(tmp_path):
    src = tmp_path / "src"
    _abandoned(src, "mcap", big=True)
    (mcap_file,) = src.glob("*.mcap")
    data = mcap_file.read_bytes()
    previous = -1
    for k, cut in enumerate(
        [0, 7, 40, len(data) // 3, len(data) // 2 + 13, len(data) - 5, len(data)]
    ):
        seg = tmp_path / f"cut{k}"
        seg.mkdir()
        (seg / mcap_file.name).write_bytes(data[:cut])
        report = recover(seg)
        msgs = [m for m in bag_io.iter_messages(seg) if m.topic == "/cosfly/cmd/waypoint"]
        # what comes back is exactly a prefix of what was written, growing with the cut
        assert [m.msg.dx for m in msgs] == [float(i) for i in range(len(msgs))]
        assert len(msgs) >= previous
        previous = len(msgs)
        assert report.topics.get("/cosfly/cmd/waypoint", 0) == len(msgs)
    assert previous == 60  # the whole file: everything flushed is back


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_unflushed_tail_is_the_only_loss(tmp_path, storage):
    seg = tmp_path / "seg"
    writer = _abandoned(seg, storage, n=25, flush_every=10)  # 20 flushed, 5 not
    report = recover(seg, out=tmp_path / "fixed")
    assert report.messages == 20
    assert [m.timestamp for m in bag_io.iter_messages(tmp_path / "fixed")] == list(
        range(1000, 1020)
    )
    assert bag_io.find_unclosed(tmp_path) == [seg]  # --out leaves the original alone
    del writer


def test_bad_segments_are_refused_with_the_file_named(tmp_path):
    closed = tmp_path / "closed"
    with bag_io.BagWriter(closed) as w:
        w.write("/x", "cosfly_msgs/msg/WaypointDelta", 1, _wp(1))
    with pytest.raises(RecoveryError, match="already a closed bag"):
        recover(closed)
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(RecoveryError, match="junk.mcap: not an mcap"):
        recover(junk)
    assert not list(tmp_path.glob(".*recovering"))  # nothing half-written left behind
    (tmp_path / "nothing").mkdir()
    with pytest.raises(RecoveryError, match="no .mcap or .db3"):
        recover(tmp_path / "nothing")


def test_cli_recovers_a_tree_and_reports(tmp_path, capsys):
    out = tmp_path / "rec"
    _abandoned(out / "ep-1" / "seg-0000", "mcap", n=30)
    _abandoned(out / "ep-2" / "seg-0003", "sqlite3", n=30)
    with bag_io.BagWriter(out / "ep-1" / "seg-0001") as w:
        w.write("/x", "cosfly_msgs/msg/WaypointDelta", 1, _wp(1))
    assert bag_cli(["recover", str(out), "--json"]) == 0
    reports = json.loads(capsys.readouterr().out)
    assert sorted(r["messages"] for r in reports) == [30, 30]
    assert bag_io.find_unclosed(out) == []
    assert len(bag_io.find_bags(out)) == 3
    assert bag_cli(["recover", str(out)]) == 0  # nothing left: says so, succeeds
    assert "nothing to recover" in capsys.readouterr().out
    assert bag_cli(["info", str(out), "--json"]) == 0
    infos = json.loads(capsys.readouterr().out)
    assert sum(i["message_count"] for i in infos) == 61
    assert bag_cli(["recover", str(tmp_path / "missing")]) == 2
    shutil.rmtree(out / "ep-1" / "seg-0001")
    assert bag_cli(["info", str(tmp_path / "missing")]) == 1
    assert "missing" in capsys.readouterr().err
