"""Rebuild an unclosed bag segment (a recorder killed with SIGKILL, a full disk, a crash).

rosbags writes the mcap summary and metadata.yaml only when a bag is closed, and commits
sqlite3 only at close, so a killed writer leaves a folder no reader opens. The recorder
flushes every ``flush_seconds`` (``BagWriter.flush``: mcap chunk closed and written, sqlite3
transaction committed), so the disk holds every message up to the last flush.

What is recoverable:
- mcap: every message in a complete chunk, with its schema and channel (the official
  ``mcap`` StreamReader reads record by record and stops at the first truncated record).
  A partly written last chunk is lost: at most ``flush_seconds`` of data.
- sqlite3: every committed row (sqlite's rollback journal undoes a half-written
  transaction when the copy is opened): again at most ``flush_seconds`` of data.

``recover(segment)`` writes a proper closed rosbag2 folder (same storage, metadata.yaml)
in place of the segment and keeps the original as ``<segment>.unclosed`` next to it (or
writes to ``out`` and leaves the original untouched).
"""

from __future__ import annotations

import shutil
import sqlite3
import tempfile
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import suppress
from dataclasses import dataclass, field
from pathlib import Path

from rosbags.interfaces import MessageDefinition, MessageDefinitionFormat
from rosbags.rosbag2.metadata import parse_qos
from rosbags.typesys import Stores, get_typestore

from cosfly_eval.bag_io import UNCLOSED_SUFFIX, BagError, BagWriter, _parse_msgdef


class RecoveryError(BagError):
    """The segment cannot be recovered (not a segment, already closed, unreadable)."""


@dataclass
class RecoveredTopic:
    topic: str
    msgtype: str
    encoding: str  # ros2msg or ros2idl
    msgdef: str
    qos: str  # offered_qos_profiles as stored (YAML), may be empty
    rihs01: str = ""


@dataclass
class RecoveryReport:
    segment: str
    output: str
    storage: str
    messages: int = 0
    topics: dict[str, int] = field(default_factory=dict)
    truncated: bool = False  # the source ended inside a record (the usual case after kill -9)
    seconds: float = 0.0


def _source_file(segment: Path) -> tuple[Path, str]:
    if segment.is_file():
        segment = segment.parent
    if not segment.is_dir():
        raise RecoveryError(f"{segment}: no such segment folder")
    if (segment / "metadata.yaml").exists():
        raise RecoveryError(f"{segment}: already a closed bag (has metadata.yaml)")
    for ext, storage in (("*.mcap", "mcap"), ("*.db3", "sqlite3")):
        files = sorted(segment.glob(ext))
        if files:
            return files[0], storage
    raise RecoveryError(f"{segment}: holds no .mcap or .db3 file")


def _read_mcap(path: Path, report: RecoveryReport) -> Iterator[tuple[RecoveredTopic, int, bytes]]:
    """(topic, log_time ns, CDR bytes) of every message in a complete chunk, in file order."""
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    schemas: dict[int, Schema] = {}
    topics: dict[int, RecoveredTopic] = {}
    with open(path, "rb") as f:
        magic = f.read(8)
        if len(magic) < 8:
            report.truncated = True
            return  # killed before anything reached the disk: an empty bag
        if magic != b"\x89MCAP0\r\n":
            raise RecoveryError(f"{path}: not an mcap file")
        f.seek(0)
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    schema = schemas.get(record.schema_id)
                    if schema is None:
                        continue  # a channel without schema cannot be decoded by anyone
                    topics[record.id] = RecoveredTopic(
                        record.topic,
                        schema.name,
                        schema.encoding,
                        schema.data.decode(),
                        record.metadata.get("offered_qos_profiles", ""),
                        record.metadata.get("topic_type_hash", ""),
                    )
                elif isinstance(record, Message) and record.channel_id in topics:
                    yield topics[record.channel_id], record.log_time, record.data
        except Exception:  # EndOfFile / struct errors at the truncated tail
            report.truncated = True


def _read_sqlite(path: Path, report: RecoveryReport) -> Iterator[tuple[RecoveredTopic, int, bytes]]:
    """Committed rows of a rosbag2 sqlite3 file, read from a copy (the copy's hot journal,
    if any, is rolled back by sqlite on open; the original is not touched)."""
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / path.name
        shutil.copy2(path, copy)
        journal = path.with_name(path.name + "-journal")
        if journal.exists():
            report.truncated = True
            shutil.copy2(journal, copy.with_name(copy.name + "-journal"))
        conn = sqlite3.connect(copy)
        try:
            defs = {
                row[0]: (row[1], row[2], row[3])
                for row in conn.execute(
                    "SELECT topic_type, encoding, encoded_message_definition, type_description_hash"
                    " FROM message_definitions"
                )
            }
            topics = {}
            for tid, name, msgtype, qos, digest in conn.execute(
                "SELECT id, name, type, offered_qos_profiles, type_description_hash FROM topics"
            ):
                encoding, msgdef, def_digest = defs.get(msgtype, ("ros2msg", "", ""))
                topics[tid] = RecoveredTopic(
                    name, msgtype, encoding, msgdef, qos, digest or def_digest
                )
            for tid, timestamp, data in conn.execute(
                "SELECT topic_id, timestamp, data FROM messages ORDER BY timestamp, id"
            ):
                if tid in topics:
                    yield topics[tid], timestamp, data
        except sqlite3.DatabaseError as err:
            raise RecoveryError(f"{path}: unreadable sqlite3 file: {err}") from None
        finally:
            conn.close()


def _rihs01(topic: RecoveredTopic) -> str:
    """The type hash, recomputed from the stored definition when the file lacks it (rosbags
    keeps mcap hashes only in the summary written at close)."""
    if topic.rihs01:
        return topic.rihs01
    fmt = (
        MessageDefinitionFormat.IDL if topic.encoding == "ros2idl" else MessageDefinitionFormat.MSG
    )
    store = get_typestore(Stores.EMPTY)
    store.register(_parse_msgdef(topic.msgtype, MessageDefinition(fmt, topic.msgdef)))
    return store.hash_rihs01(topic.msgtype)


def recover(segment: Path | str, out: Path | str | None = None) -> RecoveryReport:
    """Rebuild the unclosed ``segment`` as a closed rosbag2 folder.

    out: where to write the closed bag (must not exist); default: in place of ``segment``,
    whose original is kept as ``<segment>.unclosed``. Raises RecoveryError.
    """
    t0 = time.perf_counter()
    segment = Path(segment)
    source, storage = _source_file(segment)
    segment = source.parent
    target = Path(out) if out is not None else segment
    staging = target.with_name(f".{target.name}.recovering")
    if out is not None and target.exists():
        raise RecoveryError(f"{target}: exists already, not overwriting")
    if staging.exists():
        shutil.rmtree(staging)  # left over from an interrupted recovery
    report = RecoveryReport(str(segment), str(target), storage)
    read = _read_mcap if storage == "mcap" else _read_sqlite
    counts: Counter[str] = Counter()
    writer = BagWriter(staging, storage=storage)
    try:
        added: set[tuple[str, str]] = set()
        for topic, timestamp, data in read(source, report):
            key = (topic.topic, topic.msgtype)
            if key not in added:
                writer.add_connection(
                    topic.topic,
                    topic.msgtype,
                    qos=parse_qos(topic.qos) if topic.qos else (),
                    msgdef=topic.msgdef,
                    rihs01=_rihs01(topic),
                )
                added.add(key)
            writer.write(topic.topic, topic.msgtype, timestamp, data)
            counts[topic.topic] += 1
        writer.close()
    except BaseException:
        with suppress(Exception):
            writer.close()
        shutil.rmtree(staging, ignore_errors=True)
        raise
    if out is None:
        kept = segment.with_name(segment.name + UNCLOSED_SUFFIX)
        if kept.exists():
            shutil.rmtree(staging, ignore_errors=True)
            raise RecoveryError(f"{kept}: exists already; move it away and retry")
        segment.rename(kept)
    staging.rename(target)
    report.messages = sum(counts.values())
    report.topics = dict(counts)
    report.seconds = time.perf_counter() - t0
    return report
