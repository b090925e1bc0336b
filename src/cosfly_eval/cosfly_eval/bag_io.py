"""Rosbag2 reading and writing for CosFly, on top of ``rosbags`` (no rclpy needed).

Reading API (what the evaluator and other tools use):

- ``find_bags(path) -> list[Path]``: the closed bags at or under ``path``, sorted: rosbag2
  folders (with ``metadata.yaml``) and complete .mcap files outside them (other mcap
  writers); a .mcap/.db3 file named directly is taken as is. ``path`` may be one bag, a
  recorder output folder (``<output>/<episode_id>/seg-0003/``) or anything above.
  Unclosed segments are skipped; ``find_unclosed(path)`` lists them (``cosfly-bag
  recover`` turns them into closed bags).
- ``iter_messages(paths, topics=None, skip_images=False) -> Iterator[BagMessage]``: every
  message of one or several bags (paths as for ``find_bags``), merged in bag-timestamp
  order, deserialised with the type definitions stored in the bags (so any writer that used
  the contract types works, mcap or sqlite3). ``BagMessage`` has ``topic``, ``msgtype``
  (``pkg/msg/Name``), ``timestamp`` (ns, the bag's receive time), ``rawdata`` (CDR bytes)
  and ``msg`` (a rosbags dataclass whose fields are named as in the .msg files, e.g.
  ``msg.header.stamp.sec``). ``skip_images=True`` leaves out sensor_msgs/Image and
  CompressedImage connections entirely, so their payloads are never deserialised.
  Exact repeats (same topic, timestamp and payload, e.g. latched topics the recorder writes
  again at the start of each segment) are yielded once.
  Unreadable input raises ``BagError`` whose message names the file.
- ``stamp_ns(msg) -> int``: a message's ``header.stamp`` in nanoseconds.
- ``from_rclpy(ros_msg)`` / ``to_rclpy(msg, cls)``: rclpy message <-> rosbags message
  through CDR bytes (no per-field code; rclpy imported only when called).
- ``bag_info(path) -> dict``: storage, duration, message counts per topic of one bag folder.

Writing API (recorder, recovery, tests, benchmarks):

- ``contract_typestore()``: a typestore pinned to ROS 2 Jazzy with the cosfly_msgs types
  (the 4 messages and the ResetEpisode request/response) registered from the installed
  .msg/.srv files of the cosfly_msgs package (found through the ament index).
- ``BagWriter(path, storage='mcap')``: a rosbag2 (metadata version 9) writer that takes
  raw CDR bytes (``write(topic, msgtype, timestamp_ns, rawdata)``; connections are added on
  first use) or rosbags messages (``write_msg``), and ``flush()``, which puts everything
  written so far on disk in a form ``cosfly-bag recover`` can restore after a kill -9 (mcap:
  closes the open chunk and flushes the file; sqlite3: commits the transaction).
"""

from __future__ import annotations

import functools
import hashlib
import heapq
from collections.abc import Iterable, Iterator, Sequence
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cosfly_sim.conventions import stamp_to_ns
from rosbags.interfaces import MessageDefinition, MessageDefinitionFormat, Qos
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
from rosbags.typesys.msg import normalize_msgtype
from rosbags.typesys.store import Typestore

ROSBAG2_VERSION = 9
"""Jazzy's rosbag2 metadata version."""

COSFLY_MSGS = ("WaypointDelta", "TargetTruth", "TrackerOutput", "EpisodeStatus")
COSFLY_SRVS = ("ResetEpisode",)
IMAGE_TYPES = frozenset({"sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"})
STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}


class BagError(RuntimeError):
    """A bag that cannot be read or written; the message names the file."""


def cosfly_msgs_share() -> Path:
    """The installed share folder of cosfly_msgs (holds msg/*.msg and srv/*.srv)."""
    from ament_index_python.packages import get_package_share_directory

    return Path(get_package_share_directory("cosfly_msgs"))


def contract_type_texts(share: Path | None = None) -> dict[str, str]:
    """``{'cosfly_msgs/msg/Name': msg text}`` for every contract type, read from the
    installed interface files; a service becomes ``..._Request`` and ``..._Response``."""
    share = share or cosfly_msgs_share()
    texts: dict[str, str] = {}
    for name in COSFLY_MSGS:
        texts[f"cosfly_msgs/msg/{name}"] = (share / "msg" / f"{name}.msg").read_text()
    for name in COSFLY_SRVS:
        srv = (share / "srv" / f"{name}.srv").read_text()
        lines = srv.splitlines()
        split = next(i for i, line in enumerate(lines) if line.strip() == "---")
        texts[f"cosfly_msgs/srv/{name}_Request"] = "\n".join(lines[:split]) + "\n"
        texts[f"cosfly_msgs/srv/{name}_Response"] = "\n".join(lines[split + 1 :]) + "\n"
    return texts


@functools.cache
def contract_typestore() -> Typestore:
    """ROS 2 Jazzy types plus the cosfly_msgs contract types (cached; treat as read-only)."""
    typestore = get_typestore(Stores.ROS2_JAZZY)
    for msgtype, text in contract_type_texts().items():
        types = get_types_from_msg(text, msgtype)
        # rosbags normalises 'pkg/srv/Name_Request' to 'pkg/srv/msg/Name_Request'; undo that.
        (definition,) = types.values()
        typestore.register({msgtype: definition})
    return typestore


def stamp_ns(msg: Any) -> int:
    """``msg.header.stamp`` (or ``msg`` itself if it is a Time) in nanoseconds."""
    stamp = msg.header.stamp if hasattr(msg, "header") else msg
    return stamp_to_ns(stamp.sec, stamp.nanosec)


def _msgtype_of(ros_msg: Any) -> str:
    module = type(ros_msg).__module__.split(".")  # e.g. cosfly_msgs.msg._tracker_output
    return f"{module[0]}/{module[1]}/{type(ros_msg).__name__}"


def from_rclpy(ros_msg: Any, typestore: Typestore | None = None) -> Any:
    """An rclpy message as a rosbags message (via its CDR bytes)."""
    from rclpy.serialization import serialize_message

    store = typestore or contract_typestore()
    return store.deserialize_cdr(serialize_message(ros_msg), _msgtype_of(ros_msg))


def to_rclpy(msg: Any, cls: type, typestore: Typestore | None = None) -> Any:
    """A rosbags message as an instance of the rclpy message class ``cls``."""
    from rclpy.serialization import deserialize_message

    store = typestore or contract_typestore()
    return deserialize_message(bytes(store.serialize_cdr(msg, msg.__msgtype__)), cls)


# --------------------------------------------------------------------------- reading


@dataclass
class BagMessage:
    topic: str
    msgtype: str
    timestamp: int  # ns, bag (receive) time
    rawdata: bytes
    msg: Any  # rosbags dataclass


MCAP_MAGIC = b"\x89MCAP0\r\n"
UNCLOSED_SUFFIX = ".unclosed"
"""``cosfly-bag recover`` keeps the original of a rebuilt segment as ``<segment>.unclosed``."""


def _complete_mcap(path: Path) -> bool:
    """An mcap file that was closed: it ends with the magic bytes after its footer."""
    try:
        size = path.stat().st_size
        if size < 2 * len(MCAP_MAGIC):
            return False
        with open(path, "rb") as f:
            f.seek(size - len(MCAP_MAGIC))
            return f.read() == MCAP_MAGIC
    except OSError:
        return False


def find_bags(path: Path | str) -> list[Path]:
    """Closed bags at or under ``path``, sorted: rosbag2 folders (with metadata.yaml) and
    complete .mcap files outside them (written by other mcap writers). A .mcap or .db3 file
    named directly is taken as it is."""
    path = Path(path)
    if not path.exists():
        raise BagError(f"{path}: no such file or folder")
    if path.is_file():
        if path.name == "metadata.yaml":
            return [path.parent]
        if path.suffix in (".mcap", ".db3"):
            return [path]
        raise BagError(f"{path}: not a bag (expected a rosbag2 folder, .mcap or .db3)")
    if (path / "metadata.yaml").is_file():
        return [path]
    folders = {p.parent for p in path.rglob("metadata.yaml")}
    files = {
        p
        for p in path.rglob("*.mcap")
        if p.parent not in folders
        and not p.parent.name.endswith(UNCLOSED_SUFFIX)
        and _complete_mcap(p)
    }
    return sorted(folders | files)


def find_unclosed(path: Path | str) -> list[Path]:
    """Segment folders at or under ``path`` that hold a .db3 or an incomplete .mcap file but
    no metadata.yaml (a killed recorder), except kept originals of recovered ones."""
    path = Path(path)
    if path.is_file():
        return []
    folders = {p.parent for p in path.rglob("*.db3")}
    folders |= {p.parent for p in path.rglob("*.mcap") if not _complete_mcap(p)}
    return sorted(
        f
        for f in folders
        if not (f / "metadata.yaml").exists()
        and not f.name.endswith(UNCLOSED_SUFFIX)
        and not f.name.startswith(".")
    )


def _as_bag_list(paths: Path | str | Sequence[Path | str]) -> list[Path]:
    if isinstance(paths, (str, Path)):
        paths = [paths]
    bags: list[Path] = []
    for p in paths:
        bags += find_bags(p)
    return bags


def iter_messages(
    paths: Path | str | Sequence[Path | str],
    topics: Iterable[str] | None = None,
    skip_images: bool = False,
) -> Iterator[BagMessage]:
    """Messages of the bags at/under ``paths`` in timestamp order (see module docstring)."""
    from rosbags.rosbag2 import Reader

    bags = _as_bag_list(paths)
    if not bags:
        shown = [paths] if isinstance(paths, (str, Path)) else list(paths)
        raise BagError(f"{', '.join(map(str, shown))}: no closed rosbag2 folder found")
    wanted = set(topics) if topics is not None else None
    with ExitStack() as stack:
        streams = []
        connections = []
        for bag in bags:
            try:
                reader = stack.enter_context(Reader(bag))
            except Exception as err:  # rosbags raises several error types for bad files
                raise BagError(f"{bag}: cannot open bag: {err}") from None
            conns = [
                c
                for c in reader.connections
                if (wanted is None or c.topic in wanted)
                and not (skip_images and c.msgtype in IMAGE_TYPES)
            ]
            connections += conns
            if conns:
                streams.append(_guarded(bag, reader.messages(connections=conns)))
        if not streams:
            return
        typestore = _typestore_for(bags, connections)
        dedupe = len(bags) > 1  # repeats only happen across segments
        seen: set[tuple[str, int, bytes]] = set()
        last_ts = None
        for conn, timestamp, rawdata in heapq.merge(*streams, key=lambda x: x[1]):
            if dedupe:
                if timestamp != last_ts:
                    seen.clear()  # repeats share a timestamp, so ``seen`` stays small
                    last_ts = timestamp
                key = (conn.topic, timestamp, hashlib.blake2b(rawdata, digest_size=16).digest())
                if key in seen:
                    continue
                seen.add(key)
            try:
                msg = typestore.deserialize_cdr(rawdata, conn.msgtype)
            except Exception as err:
                raise BagError(
                    f"{conn.owner.path if hasattr(conn.owner, 'path') else _names(bags)}: "
                    f"cannot decode a {conn.msgtype} message on {conn.topic}: {err}"
                ) from None
            yield BagMessage(conn.topic, conn.msgtype, timestamp, rawdata, msg)


def _guarded(bag: Path, messages: Iterator) -> Iterator:
    """Re-raise storage errors (truncated or corrupt files) as BagError naming the bag."""
    try:
        yield from messages
    except Exception as err:
        raise BagError(f"{bag}: cannot read messages: {err}") from None


def _parse_msgdef(msgtype: str, msgdef: MessageDefinition) -> dict:
    """Type definitions from one connection's stored message definition."""
    if msgdef.format == MessageDefinitionFormat.MSG:
        types = get_types_from_msg(msgdef.data, msgtype)
        wrong = normalize_msgtype(msgtype)  # 'pkg/srv/X_Request' comes back as 'pkg/srv/msg/..'
        if wrong != msgtype and wrong in types:
            types[msgtype] = types.pop(wrong)
        return types
    sep = "=" * 80 + "\n"
    types = {}
    if msgdef.data.startswith(f"{sep}IDL: "):
        for part in msgdef.data.split(sep)[1:]:
            types.update(get_types_from_idl(part.split("\n", 1)[1]))
    else:
        types.update(get_types_from_idl(msgdef.data))
    return types


def _typestore_for(bags: Sequence[Path], connections: Sequence) -> Typestore:
    """A typestore built from the definitions stored in the bags; types a bag does not
    define (older writers) come from the contract typestore."""
    types: dict = {}
    for conn in connections:
        if conn.msgdef.format == MessageDefinitionFormat.NONE or conn.msgtype in types:
            continue
        try:
            types.update(_parse_msgdef(conn.msgtype, conn.msgdef))
        except Exception as err:
            raise BagError(
                f"{_names(bags)}: bad message definition of {conn.msgtype}: {err}"
            ) from None
    default = contract_typestore().fielddefs
    missing = {c.msgtype for c in connections} - set(types)
    if missing - set(default):
        raise BagError(f"{_names(bags)}: no type definition for {sorted(missing - set(default))}")
    if missing:
        types = {**default, **types}
    typestore = get_typestore(Stores.EMPTY)
    try:
        typestore.register(types)
    except Exception as err:
        raise BagError(f"{_names(bags)}: conflicting type definitions: {err}") from None
    return typestore


def _names(bags: Sequence[Path]) -> str:
    return str(bags[0]) if len(bags) == 1 else f"{bags[0]} (+{len(bags) - 1} more)"


def bag_info(path: Path | str) -> dict:
    """Storage, start, duration and per-topic counts of one closed bag folder."""
    from rosbags.rosbag2 import Reader

    path = Path(path)
    try:
        with Reader(path) as reader:
            return {
                "path": str(path),
                "storage": "mcap"
                if (path.suffix == ".mcap" if path.is_file() else any(path.glob("*.mcap")))
                else "sqlite3",
                "start_ns": reader.start_time if reader.message_count else 0,
                "duration_s": reader.duration / 1e9 if reader.message_count else 0.0,
                "message_count": reader.message_count,
                "topics": {
                    c.topic: {"type": c.msgtype, "count": c.msgcount} for c in reader.connections
                },
            }
    except Exception as err:
        raise BagError(f"{path}: cannot open bag: {err}") from None


# --------------------------------------------------------------------------- writing


class BagWriter:
    """A rosbag2 writer for raw CDR bytes with crash-safe ``flush()``.

    path: the bag folder to create (must not exist). storage: 'mcap' or 'sqlite3'.
    Use as a context manager or call ``close()``; after a kill -9, what was written before
    the last ``flush()`` can be restored with ``cosfly_eval.recovery.recover``.
    """

    def __init__(self, path: Path | str, storage: str = "mcap", typestore: Typestore | None = None):
        if storage not in STORAGES:
            raise BagError(f"{path}: unknown storage {storage!r} (use mcap or sqlite3)")
        self.path = Path(path)
        self.storage = storage
        self.typestore = typestore or contract_typestore()
        self._writer = Writer(self.path, version=ROSBAG2_VERSION, storage_plugin=STORAGES[storage])
        self._writer.open()
        self._connections: dict[str, Any] = {}
        self.message_count = 0
        self.bytes_written = 0
        self.closed = False

    def add_connection(
        self,
        topic: str,
        msgtype: str,
        qos: Sequence[Qos] = (),
        msgdef: str | None = None,
        rihs01: str | None = None,
    ):
        """Register a topic (done on first write otherwise); msgdef/rihs01 default to the
        typestore's definitions."""
        key = (topic, msgtype)
        if key not in self._connections:
            kwargs = {"msgdef": msgdef, "rihs01": rihs01} if msgdef and rihs01 else {}
            try:
                self._connections[key] = self._writer.add_connection(
                    topic,
                    msgtype,
                    typestore=self.typestore,
                    offered_qos_profiles=list(qos),
                    **kwargs,
                )
            except Exception as err:  # unknown type, typically
                raise BagError(
                    f"{self.path}: cannot add topic {topic} ({msgtype}): {err}"
                ) from None
        return self._connections[key]

    def write(self, topic: str, msgtype: str, timestamp: int, rawdata: bytes | memoryview) -> None:
        """Write one CDR-serialised message; ``timestamp`` in ns."""
        conn = self._connections.get((topic, msgtype)) or self.add_connection(topic, msgtype)
        self._writer.write(conn, int(timestamp), rawdata)
        self.message_count += 1
        self.bytes_written += len(rawdata)

    def write_msg(self, topic: str, msg: Any, timestamp: int) -> None:
        """Serialise a rosbags message with the typestore and write it."""
        msgtype = msg.__msgtype__
        self.write(topic, msgtype, timestamp, self.typestore.serialize_cdr(msg, msgtype))

    def flush(self) -> None:
        """Make everything written so far recoverable after the process dies.

        Reaches into rosbags' storage writers (pinned rosbags 0.11): mcap keeps messages in an
        in-memory chunk until it holds 1 MiB, so we close the chunk early; sqlite3 keeps one
        transaction for the whole bag, so we commit it."""
        storage = self._writer.storage
        if storage is None:
            return
        try:
            if self.storage == "mcap":
                if storage.chunk.bio.tell():
                    storage.close_chunk()
                storage.bio.flush()
            else:
                storage.conn.commit()
        except AttributeError as err:
            raise BagError(
                f"{self.path}: cannot flush, rosbags internals changed ({err}); pin rosbags 0.11"
            ) from None

    def close(self) -> None:
        """Write the mcap summary / commit, and metadata.yaml: the bag is closed."""
        if not self.closed:
            self._writer.close()
            self.closed = True

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
