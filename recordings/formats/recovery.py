"""Read what a killed or interrupted writer left behind: recordings without their index or summary.

A capture killed before it closes its recording leaves an MCAP file without its summary and footer, a
ROS 1 bag whose header says it has no index, a ROS 2 bag folder without ``metadata.yaml`` and, for
sqlite3 storage, a database with its ``-wal`` file. A file cut short (a copy that stopped, a full
disk) looks the same. The readers here scan such a file record by record, as ``rosbag reindex`` does,
index every message they can read, and stream them in log-time order like the normal readers; what
they could not read is described in :class:`Recovery`. The normal readers stay the path for intact
files: these run only when a recording cannot be opened normally.
"""

from __future__ import annotations

import os
import sqlite3
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Footer, Message, Schema
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from rosbags.rosbag1.reader import Header, ReaderError, RecordType, decompressors, read_bytes, read_uint32
from rosbags.typesys import Stores

from cellscan.recordings.formats.errors import RecordingFormatError
from cellscan.recordings.formats.reader import (
    MCAP_MAGIC,
    ROSBAG1_MAGIC,
    McapRecording,
    Recording,
    Sqlite3Recording,
    TopicInfo,
    normalize_msgtype,
    one_line,
    typestore_from_schemas,
)

if TYPE_CHECKING:
    from collections.abc import Iterator


@dataclass(frozen=True)
class Recovery:
    """What a recovery scan read from a recording and what it could not.

    Attributes:
        reason: Why the recording could not be read normally.
        recovered: Messages read, by topic.
        lost: What is known to be missing (a cut-off tail, a chunk that failed its CRC, ...).
    """

    reason: str
    recovered: dict[str, int]
    lost: tuple[str, ...]

    @property
    def messages(self) -> int:
        """Messages recovered on all topics."""
        return sum(self.recovered.values())

    def describe(self) -> str:
        """One line for reports: why, how many messages (per topic), what was lost."""
        topics = ", ".join(f"{topic} {n}" for topic, n in sorted(self.recovered.items()))
        lost = "; ".join(self.lost) or "nothing known"
        return f"recovered {self.messages} messages ({topics}) because {self.reason}; lost: {lost}"

    def to_json(self) -> dict[str, Any]:
        """JSON-ready form for manifests."""
        return {
            "reason": self.reason,
            "messages": self.messages,
            "recovered": dict(sorted(self.recovered.items())),
            "lost": list(self.lost),
        }


UNWRITTEN = "any messages its writer had not yet written out when it stopped"

# One message found by a scan: (log time, file order, where its record is, offset inside a chunk).
# Where is a chunk's file offset; messages outside chunks have offset -1 and the record's file offset.
_Entry = tuple[int, int, int, int]


@dataclass
class _Scan:
    """What a scan found: channels (id -> topic, type), message entries per channel, losses."""

    channels: dict[int, tuple[str, str]] = field(default_factory=dict)
    entries: dict[int, list[_Entry]] = field(default_factory=dict)
    lost: list[str] = field(default_factory=list)
    order: int = 0

    def add(self, channel: int, log_time: int, where: int, offset: int) -> None:
        self.entries.setdefault(channel, []).append((log_time, self.order, where, offset))
        self.order += 1

    def orphans(self) -> None:
        """Drop messages whose channel record was never read, and say so."""
        for cid in sorted(set(self.entries) - set(self.channels)):
            n = len(self.entries.pop(cid))
            self.lost.append(f"{n} messages on connection {cid}, whose definition was not found")


class _ScannedRecording(Recording):
    """A recording read from a scan's index; subclasses fetch and deserialize one message."""

    def _finish(self, scan: _Scan, reason: str) -> None:
        scan.orphans()
        counts: dict[str, int] = {}
        for cid, (topic, _) in scan.channels.items():
            counts[topic] = counts.get(topic, 0) + len(scan.entries.get(cid, []))
        if not any(counts.values()):
            known = [item for item in scan.lost if item != UNWRITTEN]
            lost = f" ({'; '.join(known)})" if known else ""
            raise RecordingFormatError(
                f"{self.path}: {reason}, and it is truncated before its first readable message{lost}"
            )
        self._scan = scan
        self.topics = {
            topic: TopicInfo(topic, msgtype, counts[topic]) for topic, msgtype in scan.channels.values()
        }
        times = [e[0] for entries in scan.entries.values() for e in entries]
        self.start_ns, self.end_ns = min(times), max(times)
        self.recovery = Recovery(reason, {t: n for t, n in counts.items() if n}, tuple(scan.lost))
        self.notes.append(self.recovery.describe())

    def _raw(self, topics: set[str]) -> Iterator[tuple[str, int, Any]]:
        wanted = [
            (entry, cid)
            for cid, (topic, _) in self._scan.channels.items()
            if topic in topics
            for entry in self._scan.entries.get(cid, [])
        ]
        wanted.sort()
        for (log_time, _, where, offset), cid in wanted:
            topic, msgtype = self._scan.channels[cid]
            yield topic, log_time, self._message(cid, msgtype, where, offset)

    def _message(self, cid: int, msgtype: str, where: int, offset: int) -> Any:
        raise NotImplementedError


def _tail(size: int, end: int, what: str) -> str:
    return f"the last {size - end} bytes (from byte {end} on) {what}"


class McapRecovery(_ScannedRecording):
    """An MCAP file without its summary (or footer), read by streaming its records."""

    def __init__(self, path: Path, reason: str, *, fmt: str | None = None, label: Path | None = None) -> None:
        super().__init__(path=label or path)
        self._source = path
        self._file: BinaryIO = path.open("rb")
        self._chunk: tuple[int, list[Any]] = (-1, [])
        try:
            schemas, scan, encodings = self._scan_file()
            self._channel_encoding = encodings
            self._store = typestore_from_schemas(
                ((s.name, s.encoding, s.data) for s in schemas.values()), path
            )
            names = {"cdr": "ROS 2 CDR", "ros1": "ROS 1"}
            labels = ", ".join(sorted({names.get(e, e) for e in encodings.values()})) or "empty"
            self.format = fmt or f"MCAP ({labels})"
            self._finish(scan, reason)
        except BaseException:
            self._file.close()
            raise

    def _scan_file(self) -> tuple[dict[int, Schema], _Scan, dict[int, str]]:
        size = os.fstat(self._file.fileno()).st_size
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        scan = _Scan()
        end = len(MCAP_MAGIC)
        footer = False

        def take(record: Any, where: int, offset: int) -> None:
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                scan.add(record.channel_id, record.log_time, where, offset)

        self._file.seek(0)
        reader = StreamReader(self._file, emit_chunks=True)
        try:
            for record in reader.records:
                start, end = end, self._file.tell()
                if isinstance(record, Chunk):
                    try:
                        for i, inner in enumerate(breakup_chunk(record, validate_crc=True)):
                            take(inner, start, i)
                    except (CRCValidationError, McapError, ValueError, EOFError, IndexError) as exc:
                        scan.lost.append(
                            f"the chunk at byte {start} (log time {record.message_start_time} .. "
                            f"{record.message_end_time} ns) is unreadable ({one_line(exc)})"
                        )
                else:
                    take(record, start, -1)
                footer = footer or isinstance(record, Footer)
        except Exception as exc:  # a record cut off or garbled: everything after it is lost
            if end < size:
                scan.lost.append(_tail(size, end, f"hold no complete record ({one_line(exc)})"))
        if not footer:
            scan.lost.append(UNWRITTEN)
        for cid, channel in channels.items():
            if channel.schema_id in schemas:
                scan.channels[cid] = (channel.topic, normalize_msgtype(schemas[channel.schema_id].name))
        return schemas, scan, {cid: ch.message_encoding for cid, ch in channels.items()}

    def close(self) -> None:
        """Close the file."""
        self._file.close()

    def _record(self, where: int) -> Any:
        self._file.seek(where)
        stream = ReadDataStream(self._file)
        opcode, length = stream.read1(), stream.read8()
        if opcode == Opcode.CHUNK:
            return Chunk.read(stream)
        return Message.read(stream, length)

    def _message(self, cid: int, msgtype: str, where: int, offset: int) -> Any:
        if offset < 0:
            record = self._record(where)
        else:
            if self._chunk[0] != where:
                self._chunk = (where, breakup_chunk(self._record(where)))
            record = self._chunk[1][offset]
        encoding = self._channel_encoding[cid]
        if encoding == "ros1":
            return self._store.deserialize_ros1(record.data, msgtype)
        if encoding == "cdr":
            return self._store.deserialize_cdr(record.data, msgtype)
        topic = self._scan.channels[cid][0]
        raise RecordingFormatError(
            f"{self.path}: topic {topic} has message encoding {encoding!r}; expected cdr or ros1"
        )


class Bag1Recovery(_ScannedRecording):
    """A ROS 1 bag without a usable index, reindexed by scanning its chunks (as ``rosbag reindex``)."""

    def __init__(self, path: Path, reason: str) -> None:
        super().__init__(path=path, format="ROS 1 bag")
        self._file: BinaryIO = path.open("rb")
        self._chunk: tuple[int, BytesIO] = (-1, BytesIO())
        self._decompress: dict[int, str] = {}
        try:
            definitions: dict[int, tuple[str, str]] = {}
            scan = self._scan_file(definitions)
            self._store = typestore_from_schemas(
                ((msgtype, "ros1msg", text) for msgtype, text in dict(definitions.values()).items()),
                path,
                Stores.EMPTY,
            )
            self._finish(scan, reason)
        except BaseException:
            self._file.close()
            raise

    def _scan_file(self, definitions: dict[int, tuple[str, str]]) -> _Scan:
        size = os.fstat(self._file.fileno()).st_size
        scan = _Scan()
        self._file.seek(len(ROSBAG1_MAGIC))
        end = len(ROSBAG1_MAGIC)
        try:
            Header.read(self._file, RecordType.BAGHEADER)
            self._file.seek(read_uint32(self._file), os.SEEK_CUR)
            end = self._file.tell()
            while end < size:
                header = Header.read(self._file)
                op = header.get_uint8("op")
                if op == RecordType.CHUNK:
                    compression = header.get_string("compression")
                    data = read_bytes(self._file, read_uint32(self._file))
                    if compression not in decompressors:
                        raise ReaderError(f"chunk compression {compression!r} is not supported")
                    self._decompress[end] = compression
                    self._scan_records(BytesIO(decompressors[compression](data)), end, scan, definitions)
                elif op == RecordType.CONNECTION:
                    self._connection(header, self._file, scan, definitions)
                elif op == RecordType.MSGDATA:
                    scan.add(header.get_uint32("conn"), header.get_time("time"), end, -1)
                    read_bytes(self._file, read_uint32(self._file))
                else:  # index records: rebuilt from the chunks themselves
                    read_bytes(self._file, read_uint32(self._file))
                end = self._file.tell()
        except (ReaderError, KeyError, ValueError, OSError) as exc:
            scan.lost.append(_tail(size, end, f"hold no complete record ({one_line(exc)})"))
        scan.lost.append(UNWRITTEN)
        return scan

    @staticmethod
    def _connection(
        header: Header, src: BinaryIO, scan: _Scan, definitions: dict[int, tuple[str, str]]
    ) -> None:
        cid = header.get_uint32("conn")
        data = Header.read(src)
        msgtype = normalize_msgtype(data.get_string("type"))
        scan.channels[cid] = (header.get_string("topic"), msgtype)
        definitions[cid] = (msgtype, data.get_string("message_definition"))

    def _scan_records(
        self, chunk: BytesIO, where: int, scan: _Scan, definitions: dict[int, tuple[str, str]]
    ) -> None:
        length = len(chunk.getbuffer())
        while chunk.tell() < length:
            offset = chunk.tell()
            header = Header.read(chunk)
            op = header.get_uint8("op")
            if op == RecordType.CONNECTION:
                self._connection(header, chunk, scan, definitions)
            elif op == RecordType.MSGDATA:
                scan.add(header.get_uint32("conn"), header.get_time("time"), where, offset)
                chunk.seek(read_uint32(chunk), os.SEEK_CUR)
            else:
                chunk.seek(read_uint32(chunk), os.SEEK_CUR)

    def close(self) -> None:
        """Close the file."""
        self._file.close()

    def _message(self, cid: int, msgtype: str, where: int, offset: int) -> Any:
        if offset < 0:
            src: BinaryIO = self._file
            src.seek(where)
        else:
            if self._chunk[0] != where:
                self._file.seek(where)
                Header.read(self._file)
                data = read_bytes(self._file, read_uint32(self._file))
                self._chunk = (where, BytesIO(decompressors[self._decompress[where]](data)))
            src = self._chunk[1]
            src.seek(offset)
        Header.read(src)
        return self._store.deserialize_ros1(read_bytes(src, read_uint32(src)), msgtype)


def recover_sqlite3(path: Path, reason: str, fmt: str, label: Path) -> Recording:
    """Open a ROS 2 sqlite3 storage file that its writer did not finish, with what it committed.

    Raises:
        RecordingFormatError: The database cannot be read or holds no committed message.
    """
    try:
        with sqlite3.connect(f"file:{path}?mode=ro", uri=True) as db:
            rows = db.execute(
                "SELECT topics.name, COUNT(messages.id) FROM topics "
                "LEFT JOIN messages ON messages.topic_id = topics.id GROUP BY topics.id"
            ).fetchall()
        db.close()
    except sqlite3.Error as exc:
        raise RecordingFormatError(
            f"{path}: {reason}, and it cannot be read as sqlite3 ({one_line(exc)})"
        ) from exc
    counts: dict[str, int] = dict(rows)
    if not any(counts.values()):
        raise RecordingFormatError(
            f"{path}: {reason}, and the database holds no committed message (truncated before its first)"
        )
    recording = Sqlite3Recording(path, counts, fmt)
    recording.path = label
    lost = []
    if Path(f"{path}-wal").exists():
        lost.append("messages written after the writer's last commit (its -wal file is left)")
    recording.recovery = Recovery(reason, {t: n for t, n in counts.items() if n}, tuple(lost))
    recording.notes.append(recording.recovery.describe())
    return recording


def recover_ros2_storage(bag: Path, storage: Path, reason: str) -> Recording:
    """Open the storage file of a ROS 2 bag folder whose ``metadata.yaml`` is missing or unusable.

    Raises:
        RecordingFormatError: The storage holds nothing readable.
    """
    if storage.suffix == ".db3":
        return recover_sqlite3(storage, reason, "ROS 2 bag (sqlite3)", bag)
    fmt = "ROS 2 bag (mcap)"
    try:
        recording: Recording = McapRecording(storage, fmt=fmt)
    except RecordingFormatError:
        return McapRecovery(storage, reason, fmt=fmt, label=bag)
    # Intact storage, only the metadata is missing: its own summary is the index.
    recording.path = bag
    recording.recovery = Recovery(reason, {t: i.count or 0 for t, i in recording.topics.items()}, ())
    recording.notes.append(recording.recovery.describe())
    return recording
