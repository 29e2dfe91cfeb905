"""Open any supported recording and stream its deserialised messages.

Supported: ROS 1 bags (uncompressed, LZ4, BZ2 chunks; the realsense-viewer ``.bag`` layout is a ROS 1
bag), ROS 2 bag folders (MCAP or sqlite3 storage) and single ``.mcap`` files with ROS 1 or ROS 2 (CDR)
encodings. rosbags reads bags; the mcap library reads plain MCAP. Every message comes back as a rosbags
message object, whatever the format, so the code downstream sees one message model.

Every full pass over a topic is checked against the count the recording's index lists for it: a
reader that silently returns fewer messages (truncation, or rosbags' QoS matching on some ROS 2 bags)
is an error, never an empty result. A recording that cannot be opened normally because its writer did
not finish it (no index, summary or ``metadata.yaml``) or because it was cut short is read by the
scanners of :mod:`cellscan.recordings.formats.recovery`, which count what they index and say in
``Recording.recovery`` what they could not read.
"""

from __future__ import annotations

import sqlite3
from abc import ABC, abstractmethod
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from cellscan.recordings.formats.errors import RecordingFormatError

if TYPE_CHECKING:
    from cellscan.recordings.formats.recovery import Recovery

ROSBAG1_MAGIC = b"#ROSBAG V2.0\n"
MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclass(frozen=True)
class TopicInfo:
    """A topic as the recording's index describes it.

    Attributes:
        name: Topic name.
        msgtype: Message type in rosbags' normalised form (``sensor_msgs/msg/Image``).
        count: Messages the index lists, or None where the format keeps no count.
    """

    name: str
    msgtype: str
    count: int | None


@dataclass(frozen=True)
class Message:
    """One deserialised message.

    Attributes:
        topic: Topic it was recorded on.
        log_time_ns: Time the recorder logged it (bag time), in nanoseconds.
        msg: The rosbags message object.
    """

    topic: str
    log_time_ns: int
    msg: Any


def normalize_msgtype(name: str) -> str:
    """Return a message type name in rosbags' ``pkg/msg/Type`` form."""
    parts = name.split("/")
    if len(parts) == 2:
        return f"{parts[0]}/msg/{parts[1]}"
    return name


@dataclass
class Recording(ABC):
    """A recording opened for reading; use as a context manager.

    Attributes:
        path: The file or bag folder.
        format: Human-readable format, e.g. ``ROS 2 bag (mcap)``.
        topics: Index of the recording, by topic name.
        start_ns: First log time, nanoseconds.
        end_ns: Last log time, nanoseconds.
        notes: Things the reader noticed and worked around, for reports.
        recovery: What a recovery scan read and lost, when the recording could not be read normally.
    """

    path: Path
    format: str = ""
    topics: dict[str, TopicInfo] = field(default_factory=dict)
    start_ns: int = 0
    end_ns: int = 0
    notes: list[str] = field(default_factory=list)
    recovery: Recovery | None = None

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @abstractmethod
    def close(self) -> None:
        """Release the underlying files."""

    @abstractmethod
    def _raw(self, topics: set[str]) -> Iterator[tuple[str, int, Any]]:
        """Yield (topic, log time, message) for the topics, in log-time order."""

    def messages(self, topics: Iterable[str]) -> Iterator[Message]:
        """Stream the messages on ``topics`` in log-time order, checking counts at the end.

        Args:
            topics: Topic names; unknown names raise.

        Yields:
            Deserialised messages.

        Raises:
            RecordingFormatError: A topic is unknown, a message cannot be read or deserialised, or fewer
                messages were read than the index lists.
        """
        wanted = set(topics)
        unknown = sorted(wanted - set(self.topics))
        if unknown:
            raise RecordingFormatError(f"{self.path}: no topic {unknown[0]} in this recording")
        seen = dict.fromkeys(wanted, 0)
        try:
            for topic, log_time, msg in self._raw(wanted):
                seen[topic] += 1
                yield Message(topic, log_time, msg)
        except RecordingFormatError:
            raise
        except Exception as exc:  # readers raise many types; the caller needs one, naming the file
            raise RecordingFormatError(
                f"{self.path}: cannot read messages ({type(exc).__name__}: {one_line(exc)}); "
                "the file is truncated or corrupt"
            ) from exc
        self._check_counts(seen)

    def count(self, topics: Iterable[str]) -> dict[str, int]:
        """Read the topics through once and return how many messages each held (checked)."""
        seen = dict.fromkeys(topics, 0)
        for message in self.messages(seen):
            seen[message.topic] += 1
        return seen

    def _check_counts(self, seen: dict[str, int]) -> None:
        for topic, got in sorted(seen.items()):
            listed = self.topics[topic].count
            if listed is not None and got != listed:
                raise RecordingFormatError(
                    f"{self.path}: the index lists {listed} messages on {topic} but {got} could be read; "
                    "the file is truncated or corrupt"
                )


def one_line(exc: BaseException) -> str:
    """Return an exception's message folded onto one line."""
    return " ".join(str(exc).split()) or type(exc).__name__


class RosbagsRecording(Recording):
    """ROS 1 bags and ROS 2 bag folders through rosbags' AnyReader."""

    def __init__(self, path: Path, fmt: str) -> None:
        super().__init__(path=path, format=fmt)
        try:
            self._reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            self._reader.open()
        except Exception as exc:
            raise RecordingFormatError(
                f"{path}: cannot open as {fmt} ({one_line(exc)}); the file is truncated or corrupt"
            ) from exc
        counts: dict[str, int] = {}
        for conn in self._reader.connections:
            counts[conn.topic] = counts.get(conn.topic, 0) + conn.msgcount
        self.topics = {
            conn.topic: TopicInfo(conn.topic, conn.msgtype, counts[conn.topic])
            for conn in self._reader.connections
        }
        self.start_ns, self.end_ns = self._reader.start_time, self._reader.end_time
        if self.end_ns < self.start_ns:  # rosbags reports an inverted span for an empty bag
            self.start_ns = self.end_ns = 0

    def close(self) -> None:
        """Close the bag."""
        self._reader.close()

    def unreadable_topics(self) -> list[str]:
        """Topics whose index lists messages that rosbags does not return at all."""
        bad = []
        for conn in self._reader.connections:
            if conn.msgcount and next(iter(self._reader.messages(connections=[conn])), None) is None:
                bad.append(conn.topic)
        return bad

    def _raw(self, topics: set[str]) -> Iterator[tuple[str, int, Any]]:
        conns = [c for c in self._reader.connections if c.topic in topics]
        for conn, log_time, raw in self._reader.messages(connections=conns):
            yield conn.topic, log_time, self._reader.deserialize(raw, conn.msgtype)


def typestore_from_schemas(
    schemas: Iterable[tuple[str, str, str | bytes]], source: Path, base: Stores = Stores.EMPTY
) -> Typestore:
    """Build a typestore from the (name, encoding, text) schemas a recording carries.

    Types already in ``base`` keep its definition: a schema's copy of a core type may differ in
    detail (distribution) without changing the wire format of the fields ingest reads. Text given as
    bytes (an MCAP schema's data) must be UTF-8.
    """
    store = get_typestore(base)
    for name, encoding, raw in schemas:
        try:
            text = raw.decode() if isinstance(raw, bytes) else raw
            if encoding in ("ros2msg", "ros1msg", "msg"):
                types = get_types_from_msg(text, normalize_msgtype(name))
            elif encoding in ("ros2idl", "idl"):
                types = get_types_from_idl(text)
            else:
                raise RecordingFormatError(
                    f"{source}: schema {name} has encoding {encoding!r}; expected ros1msg, ros2msg or ros2idl"
                )
            store.register({k: v for k, v in types.items() if k not in store.fielddefs})
        except RecordingFormatError:
            raise
        except Exception as exc:
            raise RecordingFormatError(
                f"{source}: cannot parse the message definition of {name} ({one_line(exc)})"
            ) from exc
    return store


class McapRecording(Recording):
    """A single MCAP file (ROS 1 or ROS 2 encoding) through the mcap library."""

    def __init__(self, path: Path, *, counts: dict[str, int] | None = None, fmt: str | None = None) -> None:
        from mcap.reader import make_reader

        super().__init__(path=path)
        self._file: BinaryIO = path.open("rb")
        try:
            self._reader = make_reader(self._file)
            summary = self._reader.get_summary()
        except Exception as exc:
            self._file.close()
            raise RecordingFormatError(
                f"{path}: cannot open as MCAP ({one_line(exc)}); the file is truncated or corrupt"
            ) from exc
        if summary is None:
            self._file.close()
            raise RecordingFormatError(f"{path}: MCAP file has no summary section; the file is truncated")
        try:
            self._read_summary(summary, counts, fmt)
        except Exception as exc:
            self._file.close()
            if isinstance(exc, RecordingFormatError):
                raise
            # A damaged summary names schemas or channels that are not there, or holds text that is not.
            raise RecordingFormatError(
                f"{path}: cannot read the MCAP summary ({type(exc).__name__}: {one_line(exc)}); "
                "the file is corrupt"
            ) from exc

    def _read_summary(self, summary: Any, counts: dict[str, int] | None, fmt: str | None) -> None:
        """Take the channels, types, counts and span from the summary section."""
        path = self.path
        self._channels = summary.channels
        schemas = summary.schemas
        self._types = {
            cid: normalize_msgtype(schemas[ch.schema_id].name) for cid, ch in self._channels.items()
        }
        encodings = {ch.message_encoding for ch in self._channels.values()}
        self._store = typestore_from_schemas(((s.name, s.encoding, s.data) for s in schemas.values()), path)
        stats = summary.statistics
        listed: dict[str, int] = dict.fromkeys((ch.topic for ch in self._channels.values()), 0)
        if counts is not None:
            listed.update(counts)
        elif stats is not None:
            for cid, n in stats.channel_message_counts.items():
                listed[self._channels[cid].topic] += n
        has_counts = counts is not None or stats is not None
        self.topics = {
            ch.topic: TopicInfo(ch.topic, self._types[cid], listed[ch.topic] if has_counts else None)
            for cid, ch in self._channels.items()
        }
        names = {"cdr": "ROS 2 CDR", "ros1": "ROS 1"}
        labels = ", ".join(sorted(names.get(e, e) for e in encodings)) or "empty"
        self.format = fmt or f"MCAP ({labels})"
        if stats is not None and stats.message_count:
            self.start_ns, self.end_ns = stats.message_start_time, stats.message_end_time

    def close(self) -> None:
        """Close the file."""
        self._file.close()

    def _raw(self, topics: set[str]) -> Iterator[tuple[str, int, Any]]:
        for _schema, channel, message in self._reader.iter_messages(
            topics=sorted(topics), log_time_order=True
        ):
            msgtype = self._types[channel.id]
            if channel.message_encoding == "ros1":
                msg = self._store.deserialize_ros1(message.data, msgtype)
            elif channel.message_encoding == "cdr":
                msg = self._store.deserialize_cdr(message.data, msgtype)
            else:
                raise RecordingFormatError(
                    f"{self.path}: topic {channel.topic} has message encoding "
                    f"{channel.message_encoding!r}; expected cdr or ros1"
                )
            yield channel.topic, message.log_time, msg


class Sqlite3Recording(Recording):
    """A ROS 2 sqlite3 storage file read with sqlite3 directly (fallback for rosbags' QoS matching)."""

    def __init__(self, path: Path, counts: dict[str, int], fmt: str) -> None:
        super().__init__(path=path, format=fmt)
        try:
            self._db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
            rows = self._db.execute("SELECT id, name, type FROM topics").fetchall()
            span = self._db.execute("SELECT MIN(timestamp), MAX(timestamp) FROM messages").fetchone()
            defs = self._definitions()
        except sqlite3.Error as exc:
            raise RecordingFormatError(f"{path}: cannot read as sqlite3 ({one_line(exc)})") from exc
        self._ids = {name: tid for tid, name, _ in rows}
        self.topics = {name: TopicInfo(name, msgtype, counts.get(name, 0)) for _, name, msgtype in rows}
        self._store = typestore_from_schemas(defs, path, Stores.ROS2_HUMBLE)
        self.start_ns, self.end_ns = span if span[0] is not None else (0, 0)

    def _definitions(self) -> list[tuple[str, str, str]]:
        tables = {r[0] for r in self._db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if "message_definitions" not in tables:
            return []
        rows = self._db.execute(
            "SELECT topic_type, encoding, encoded_message_definition FROM message_definitions"
        ).fetchall()
        return [(t, e, d) for t, e, d in rows if d]

    def close(self) -> None:
        """Close the database."""
        self._db.close()

    def _raw(self, topics: set[str]) -> Iterator[tuple[str, int, Any]]:
        by_id = {self._ids[t]: t for t in topics}
        marks = ",".join("?" * len(by_id))
        query = (
            f"SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN ({marks}) ORDER BY timestamp"
        )
        for tid, stamp, data in self._db.execute(query, list(by_id)):
            topic = by_id[tid]
            yield topic, stamp, self._store.deserialize_cdr(data, self.topics[topic].msgtype)


def _storage_fallback(bag: RosbagsRecording, bad: list[str]) -> Recording:
    """Open a ROS 2 bag's storage file directly when rosbags cannot see some of its messages."""
    counts = {name: info.count or 0 for name, info in bag.topics.items()}
    files = sorted(p for p in bag.path.iterdir() if p.suffix in (".mcap", ".db3"))
    if len(files) != 1:
        raise RecordingFormatError(
            f"{bag.path}: rosbags reads no messages on {bad[0]} though metadata.yaml lists "
            f"{counts[bad[0]]}; expected one .mcap or .db3 storage file to read directly, found {len(files)}"
        )
    note = (
        f"rosbags returned no messages on {', '.join(bad)} although metadata.yaml lists them (the QoS "
        f"profiles in metadata.yaml disagree with the storage); read {files[0].name} directly"
    )
    fallback: Recording
    if files[0].suffix == ".mcap":
        fallback = McapRecording(files[0], counts=counts, fmt=bag.format)
    else:
        fallback = Sqlite3Recording(files[0], counts, bag.format)
    fallback.path = bag.path
    fallback.notes.append(note)
    return fallback


def _ros2_storage(path: Path) -> str:
    text = (path / "metadata.yaml").read_text(errors="replace")
    for line in text.splitlines():
        if line.strip().startswith("storage_identifier:"):
            return line.split(":", 1)[1].strip()
    return "unknown"


def _open_ros2_bag(path: Path) -> Recording:
    from cellscan.recordings.formats import recovery

    files = sorted(p for p in path.iterdir() if p.suffix in (".mcap", ".db3"))
    if not (path / "metadata.yaml").exists():
        if len(files) != 1:
            raise RecordingFormatError(
                f"{path}: folder has no metadata.yaml; expected a ROS 2 bag folder "
                f"(or one .mcap or .db3 storage file to recover, found {len(files)})"
            )
        reason = "the bag has no metadata.yaml (its writer did not finish it)"
        return recovery.recover_ros2_storage(path, files[0], reason)
    try:
        bag = RosbagsRecording(path, f"ROS 2 bag ({_ros2_storage(path)})")
    except RecordingFormatError as exc:
        if len(files) != 1:
            raise
        reason = f"rosbags cannot open the bag ({one_line(exc.__cause__ or exc)})"
        return recovery.recover_ros2_storage(path, files[0], reason)
    bad = bag.unreadable_topics()
    if not bad:
        return bag
    bag.close()
    return _storage_fallback(bag, bad)


def open_recording(path: Path) -> Recording:
    """Open a recording of any supported format.

    Intact recordings are read through their index. One whose index, summary or ``metadata.yaml`` is
    missing or cut off is scanned instead (:mod:`cellscan.recordings.formats.recovery`); the returned
    recording's ``recovery`` then says what was read and what was lost.

    Args:
        path: A ``.bag`` file, a ``.mcap`` file, a ROS 2 bag folder (or a file inside one), or an
            industrial_reconstruction archive folder (:mod:`cellscan.recordings.formats.archive`).

    Returns:
        The open recording; close it (or use ``with``).

    Raises:
        RecordingFormatError: The path is missing, not a recording this reader understands, or holds
            no readable message.
    """
    from cellscan.recordings.formats import recovery

    path = Path(path)
    if not path.exists():
        raise RecordingFormatError(f"{path}: no such file or folder")
    if path.is_file() and path.suffix in (".db3", ".mcap") and _in_bag_folder(path):
        path = path.parent
    if path.is_dir():
        from cellscan.recordings.formats.archive import ArchiveRecording, is_archive

        if is_archive(path):
            return ArchiveRecording(path)
        return _open_ros2_bag(path)
    with path.open("rb") as f:
        head = f.read(len(ROSBAG1_MAGIC))
    if head.startswith(MCAP_MAGIC):
        try:
            return McapRecording(path)
        except RecordingFormatError as exc:
            return recovery.McapRecovery(path, _why_mcap(path, exc))
    if head == ROSBAG1_MAGIC:
        try:
            return RosbagsRecording(path, "ROS 1 bag")
        except RecordingFormatError as exc:
            return recovery.Bag1Recovery(path, _why(exc, "the bag"))
    raise RecordingFormatError(
        f"{path}: not a recording (starts with {head[:8]!r}); "
        "expected a ROS 1 bag, an MCAP file or a ROS 2 bag folder"
    )


def _in_bag_folder(path: Path) -> bool:
    """Whether a storage file is read as its ROS 2 bag folder (a lone ``.mcap`` is a plain MCAP file)."""
    return path.suffix == ".db3" or (path.parent / "metadata.yaml").exists()


def _why_mcap(path: Path, exc: RecordingFormatError) -> str:
    with path.open("rb") as f:
        f.seek(max(0, path.stat().st_size - len(MCAP_MAGIC)))
        tail = f.read()
    if tail != MCAP_MAGIC:
        return "the MCAP file has no footer (its writer did not finish it, or it was cut short)"
    return _why(exc, "the MCAP file")


def _why(exc: RecordingFormatError, what: str) -> str:
    """Why a file needs recovery, from the error its normal reader raised."""
    cause = exc.__cause__
    text = one_line(cause) if cause is not None else str(exc).split(": ", 1)[-1]
    if "not indexed" in text:
        return f"{what} has no index (its writer did not close it)"
    if "no summary" in text:
        return f"{what} has no summary section (its writer did not finish it)"
    return f"{what} cannot be read through its index ({text})"
