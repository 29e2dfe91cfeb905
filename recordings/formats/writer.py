"""Streaming writer of robot-cell recordings in standard ROS message types.

One :class:`RecordingWriter` writes every recording format that ingest reads:

* ``ros1``: a ROS 1 bag (``.bag`` file, v2.0), messages serialized as ROS 1, ROS1_NOETIC types;
* ``ros2-mcap`` / ``ros2-sqlite3``: a rosbag2 directory (MCAP or sqlite3 storage), CDR, ROS2_HUMBLE types;
* ``mcap-ros1`` / ``mcap-ros2``: a plain ``.mcap`` file with ``ros1msg``/``ros1`` or ``ros2msg``/``cdr``
  schemas and encodings, as written by ``mcap convert`` or Foxglove tools.

Messages go to disk in batches as they are written, so the capture command can record a long scan frame
by frame and a killed capture loses at most the batch in progress: a batch ends when it holds about
1 MiB (the chunk size of the bag and MCAP writers) or spans :data:`BATCH_SPAN_NS` of log time. Each
finished chunk is handed to the operating system at once (ROS 1 bags, MCAP), and sqlite3 storage
commits each batch in WAL mode; what a killed writer leaves is read back by
:mod:`cellscan.recordings.formats.recovery`.
"""

from __future__ import annotations

import io
import struct
from dataclasses import dataclass
from functools import partial
from typing import TYPE_CHECKING, Any, BinaryIO, Protocol, get_args

import numpy as np
from mcap.writer import CompressionType
from mcap.writer import Writer as McapFileWriter
from PIL import Image
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag1 import Writer as Bag1Writer
from rosbags.rosbag1 import WriterError as Bag1WriterError
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Bag2Writer
from rosbags.rosbag2 import WriterError as Bag2WriterError
from rosbags.rosbag2.metadata import dump_qos_v8
from rosbags.rosbag2.storage_mcap import McapWriter as Bag2McapWriter
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Writer
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.msg import denormalize_msgtype
from scipy.spatial.transform import Rotation

from cellscan.recordings.formats.choices import Compression, Format
from cellscan.recordings.formats.errors import RecordingContentError, RecordingFormatError

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence
    from pathlib import Path
    from types import TracebackType

    from numpy.typing import NDArray
    from rosbags.interfaces import Connection
    from rosbags.typesys.store import Typestore

__all__ = [
    "BATCH_BYTES",
    "BATCH_SPAN_NS",
    "COMPRESSED_DEPTH_MAX_M",
    "COMPRESSED_DEPTH_QUANTIZATION",
    "Compression",
    "Format",
    "RecordingWriter",
]


_COMPRESSIONS: dict[str, tuple[str, ...]] = {
    "ros1": ("none", "lz4", "bz2"),
    "mcap-ros1": ("none", "lz4", "zstd"),
    "mcap-ros2": ("none", "lz4", "zstd"),
    # rosbag2 has no chunk compression in rosbags (only whole-file or per-message zstd): stay plain.
    "ros2-mcap": ("none",),
    "ros2-sqlite3": ("none",),
}

BATCH_BYTES = 1 << 20
"""Serialized bytes after which a batch ends (the bag and MCAP writers' own chunk size)."""
BATCH_SPAN_NS = 1_000_000_000
"""Log time a batch may span before it goes to disk: bounds what a kill loses when messages are small."""

# Topics that ROS publishes latched (ROS 1) or with transient-local durability (ROS 2).
_LATCHED_TOPICS = frozenset({"/tf_static", "/robot_description"})

# The ROS 1 Noetic store lacks tf2_msgs; this is its exact upstream definition (md5 94810edd...).
_TF_MESSAGE_ROS1 = "geometry_msgs/TransformStamped[] transforms\n"

_DEPTH_DTYPES: dict[str, np.dtype[np.generic]] = {
    "16UC1": np.dtype("<u2"),
    "mono16": np.dtype("<u2"),
    "32FC1": np.dtype("<f4"),
}

# compressed_depth_image_transport (image_transport_plugins, codec.cpp / compression_common.h): the
# 12-byte ConfigHeader is {int32 format, float32 depthParam[2]}; upstream only knows INV_DEPTH (0) and
# writes it for 16-bit PNG too, with zero (value-initialised) depth parameters.
_CONFIG_HEADER = struct.Struct("<iff")
_INV_DEPTH = 0
# Publisher defaults (compressed_depth_publisher.cpp): depth_max 10 m, depth_quantization 100.
COMPRESSED_DEPTH_MAX_M = 10.0
COMPRESSED_DEPTH_QUANTIZATION = 100.0

# What `ros2 bag record` stores as offered QoS on Humble: history/depth are not reported by DDS
# discovery (UNKNOWN, 0) and unset durations read as "infinite".
_QOS_INFINITE = QosTime(9223372036, 854775807)


def camera_info(
    msg: Callable[..., Any],
    header: Any,
    width: int,
    height: int,
    k: np.ndarray,
    d: np.ndarray,
    distortion_model: str,
) -> Any:
    """A rectified ``sensor_msgs/CameraInfo`` (R = I, P = [K | 0], no binning or ROI).

    Args:
        msg: The target typestore's message factory (type name and fields in, message out).
        header: The message's header.
        width: Image width in pixels.
        height: Image height in pixels.
        k: 3x3 camera matrix.
        d: Distortion coefficients of ``distortion_model``.
        distortion_model: E.g. ``plumb_bob``.
    """
    return msg(
        "sensor_msgs/msg/CameraInfo",
        header=header,
        height=height,
        width=width,
        distortion_model=distortion_model,
        d=d,
        k=k.reshape(-1),
        r=np.eye(3).reshape(-1),
        p=np.hstack([k, np.zeros((3, 1))]).reshape(-1),
        binning_x=0,
        binning_y=0,
        roi=msg(
            "sensor_msgs/msg/RegionOfInterest", x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        ),
    )


def _offered_qos(latched: bool) -> Qos:
    durability = QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE
    return Qos(
        QosHistory.UNKNOWN,
        0,
        QosReliability.RELIABLE,
        durability,
        _QOS_INFINITE,
        _QOS_INFINITE,
        QosLiveliness.AUTOMATIC,
        _QOS_INFINITE,
        False,
    )


class _Sink(Protocol):
    """Format-specific back end: one channel per topic, raw serialized messages."""

    def add_topic(self, topic: str, msgtype: str, *, latched: bool) -> None: ...

    def write(self, topic: str, stamp_ns: int, data: memoryview) -> None: ...

    def close(self) -> None: ...


@dataclass
class _Batch:
    """Messages written since the last batch went to disk."""

    size: int = 0
    first_ns: int | None = None

    def add(self, stamp_ns: int, size: int) -> bool:
        """Count a message; True when the batch is due to go to disk."""
        self.size += size
        if self.first_ns is None:
            self.first_ns = stamp_ns
        return self.size >= BATCH_BYTES or stamp_ns - self.first_ns >= BATCH_SPAN_NS

    def reset(self) -> None:
        self.size, self.first_ns = 0, None


class _Bag1Sink:
    """ROS 1 bag through :class:`rosbags.rosbag1.Writer`."""

    def __init__(self, path: Path, compression: str, typestore: Typestore) -> None:
        self._writer = Bag1Writer(path)
        if compression != "none":
            self._writer.set_compression(Bag1Writer.CompressionFormat[compression.upper()])
        self._typestore = typestore
        self._connections: dict[str, Connection] = {}
        self._batch = _Batch()
        self._writer.open()

    def add_topic(self, topic: str, msgtype: str, *, latched: bool) -> None:
        self._connections[topic] = self._writer.add_connection(
            topic, msgtype, typestore=self._typestore, latching=1 if latched else None
        )

    def write(self, topic: str, stamp_ns: int, data: memoryview) -> None:
        bio = self._writer.bio
        assert bio is not None
        chunks = len(self._writer.chunks)
        self._writer.write(self._connections[topic], stamp_ns, data)
        if len(self._writer.chunks) != chunks:  # rosbags wrote a full chunk
            self._batch.reset()
        elif self._batch.add(stamp_ns, len(data)):
            self._writer.write_chunk(self._writer.chunks[-1])
            self._batch.reset()
        else:
            return
        # Hand the chunk and its index records to the OS now, not when Python's buffer fills.
        bio.flush()

    def close(self) -> None:
        # Writer.close (not its __exit__, which drops the index after an error) keeps the bag indexed.
        self._writer.close()


class _Bag2Sink:
    """rosbag2 directory through :class:`rosbags.rosbag2.Writer`."""

    def __init__(self, path: Path, storage: StoragePlugin, typestore: Typestore) -> None:
        # Version 8 still stores offered QoS as a YAML string in metadata.yaml, as Humble does.
        self._writer = Bag2Writer(path, version=8, storage_plugin=storage)
        self._typestore = typestore
        self._connections: dict[str, Connection] = {}
        self._batch = _Batch()
        self._writer.open()
        self._storage = self._writer.storage
        if isinstance(self._storage, Sqlite3Writer):
            # WAL: a commit appends to the -wal file, so committing each batch stays cheap, and a
            # killed writer leaves every committed batch readable. NORMAL syncs at checkpoints only,
            # which survives a killed process (not a power cut) without an fsync per batch.
            self._storage.conn.execute("PRAGMA journal_mode=WAL")
            self._storage.conn.execute("PRAGMA synchronous=NORMAL")

    def add_topic(self, topic: str, msgtype: str, *, latched: bool) -> None:
        self._connections[topic] = self._writer.add_connection(
            topic, msgtype, typestore=self._typestore, offered_qos_profiles=[_offered_qos(latched)]
        )

    def write(self, topic: str, stamp_ns: int, data: memoryview) -> None:
        storage = self._storage
        if isinstance(storage, Sqlite3Writer):
            self._writer.write(self._connections[topic], stamp_ns, data)
            if self._batch.add(stamp_ns, len(data)):
                storage.conn.commit()
                self._batch.reset()
            return
        assert isinstance(storage, Bag2McapWriter)
        chunks = len(storage.chunks)
        self._writer.write(self._connections[topic], stamp_ns, data)
        if len(storage.chunks) != chunks:  # rosbags wrote a full chunk
            self._batch.reset()
        elif self._batch.add(stamp_ns, len(data)):
            storage.close_chunk()
            self._batch.reset()
        else:
            return
        storage.bio.flush()

    def close(self) -> None:
        if isinstance(self._storage, Sqlite3Writer):
            # A finished bag is a plain rollback-journal database again, as other tools expect.
            self._storage.conn.commit()
            self._storage.conn.execute("PRAGMA journal_mode=DELETE")
        self._writer.close()


class _McapSink:
    """Plain MCAP file through :class:`mcap.writer.Writer` (profile ``ros1`` or ``ros2``)."""

    def __init__(self, path: Path, compression: str, typestore: Typestore, *, ros_version: int) -> None:
        self._stream: BinaryIO = path.open("xb")
        try:
            self._writer = McapFileWriter(self._stream, compression=CompressionType[compression.upper()])
            self._writer.start(profile=f"ros{ros_version}", library="cellscan")
        except BaseException:
            self._stream.close()
            raise
        self._typestore = typestore
        self._ros_version = ros_version
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._batch = _Batch()

    def _schema_id(self, msgtype: str) -> int:
        if msgtype not in self._schemas:
            msgdef, _ = self._typestore.generate_msgdef(msgtype, ros_version=self._ros_version)
            # ROS 1 tools name schemas "pkg/Type", ROS 2 tools "pkg/msg/Type".
            name = denormalize_msgtype(msgtype) if self._ros_version == 1 else msgtype
            encoding = f"ros{self._ros_version}msg"
            self._schemas[msgtype] = int(self._writer.register_schema(name, encoding, msgdef.encode()))
        return self._schemas[msgtype]

    def _channel_metadata(self, msgtype: str, latched: bool) -> dict[str, str]:
        if self._ros_version == 1:
            metadata = {"md5sum": self._typestore.generate_msgdef(msgtype)[1]}
            return metadata | ({"latching": "1"} if latched else {})
        return {"offered_qos_profiles": dump_qos_v8([_offered_qos(latched)])}

    def add_topic(self, topic: str, msgtype: str, *, latched: bool) -> None:
        encoding = "ros1" if self._ros_version == 1 else "cdr"
        metadata = self._channel_metadata(msgtype, latched)
        channel = self._writer.register_channel(topic, encoding, self._schema_id(msgtype), metadata)
        self._channels[topic] = int(channel)
        self._sequence[topic] = 0

    def write(self, topic: str, stamp_ns: int, data: memoryview) -> None:
        sequence = self._sequence[topic]
        written = self._stream.tell()
        self._writer.add_message(self._channels[topic], stamp_ns, bytes(data), stamp_ns, sequence)
        self._sequence[topic] = sequence + 1
        if self._stream.tell() != written:  # the mcap writer finished a full chunk
            self._stream.flush()
            self._batch.reset()
        elif self._batch.add(stamp_ns, len(data)):
            self._writer.flush()  # type: ignore[no-untyped-call]  # mcap leaves it unannotated
            self._batch.reset()

    def close(self) -> None:
        try:
            self._writer.finish()  # type: ignore[no-untyped-call]  # mcap leaves it unannotated
        finally:
            self._stream.close()


@dataclass
class _Topic:
    msgtype: str
    count: int = 0


class RecordingWriter:
    """Writes one recording, message by message, in any format ingest reads.

    The file (or bag directory) is created by the constructor and finished by :meth:`close`; used as a
    context manager, the recording is closed, and therefore valid and indexed, even when the block
    raises (the exception then propagates). Connections are created on the first message of a topic.
    Header stamps and log times are both ``stamp_ns``; ROS 1 formats number ``Header.seq`` per topic.

    Example:
        >>> with RecordingWriter(tmp / "scan.bag", "ros1", compression="lz4") as writer:
        ...     writer.write_float32("/temperature", 1_700_000_000_000_000_000, 21.5)
    """

    def __init__(self, path: Path, fmt: Format = "ros2-mcap", *, compression: Compression = "none") -> None:
        """Create the recording.

        Args:
            path: A ``.bag`` file for ``ros1``, a bag directory for ``ros2-*``, a ``.mcap`` file for
                ``mcap-*``. It must not exist.
            fmt: Recording format.
            compression: Chunk compression: ``none``/``lz4``/``bz2`` for ``ros1``, ``none``/``lz4``/``zstd``
                for ``mcap-*``, ``none`` only for ``ros2-*``.

        Raises:
            RecordingFormatError: Unknown format, compression the format does not offer, or ``path``
                exists or cannot be created.
        """
        if fmt not in _COMPRESSIONS:
            msg = f"{path}: unknown recording format {fmt!r}; expected one of {', '.join(get_args(Format))}"
            raise RecordingFormatError(msg)
        if compression not in _COMPRESSIONS[fmt]:
            allowed = ", ".join(_COMPRESSIONS[fmt])
            msg = f"{path}: {fmt} does not offer {compression!r} compression; expected one of {allowed}"
            raise RecordingFormatError(msg)
        if path.exists():
            msg = f"{path}: already exists; refusing to overwrite"
            raise RecordingFormatError(msg)
        self._path = path
        self._ros1 = fmt in {"ros1", "mcap-ros1"}
        self._typestore = _make_typestore(ros1=self._ros1)
        self._serialize: Callable[[object, str], memoryview] = (
            self._typestore.serialize_ros1
            if self._ros1
            else partial(self._typestore.serialize_cdr, little_endian=True)
        )
        self._topics: dict[str, _Topic] = {}
        self._field_names: dict[str, dict[str, str]] = {}
        self._sink: _Sink | None = self._open_sink(fmt, compression)

    def _open_sink(self, fmt: Format, compression: str) -> _Sink:
        try:
            if fmt == "ros1":
                return _Bag1Sink(self._path, compression, self._typestore)
            if fmt in {"ros2-mcap", "ros2-sqlite3"}:
                storage = StoragePlugin.MCAP if fmt == "ros2-mcap" else StoragePlugin.SQLITE3
                return _Bag2Sink(self._path, storage, self._typestore)
            return _McapSink(self._path, compression, self._typestore, ros_version=1 if self._ros1 else 2)
        except FileExistsError as err:
            msg = f"{self._path}: already exists; refusing to overwrite"
            raise RecordingFormatError(msg) from err
        except (OSError, Bag1WriterError, Bag2WriterError) as err:
            msg = f"{self._path}: cannot create {fmt} recording: {err}"
            raise RecordingFormatError(msg) from err

    @property
    def typestore(self) -> Typestore:
        """The type store messages are built from and serialized with (register custom types here)."""
        return self._typestore

    @property
    def path(self) -> Path:
        """Where the recording is written."""
        return self._path

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        if exc is None:
            self.close()
            return
        try:
            self.close()
        except Exception as err:  # the block's own exception matters more; keep this one as a note
            exc.add_note(f"{self._path}: closing after the error failed too: {err}")

    def close(self) -> None:
        """Finish the recording (write indexes, summary, metadata). Calling it again does nothing.

        Raises:
            RecordingFormatError: The underlying writer failed to finish the file.
        """
        sink, self._sink = self._sink, None
        if sink is None:
            return
        try:
            sink.close()
        except (OSError, Bag1WriterError, Bag2WriterError) as err:
            msg = f"{self._path}: could not finish the recording: {err}"
            raise RecordingFormatError(msg) from err

    def write(self, topic: str, msgtype: str, msg: object, stamp_ns: int) -> None:
        """Write one message built from ``self.typestore.types[msgtype]``.

        Args:
            topic: Topic name.
            msgtype: ROS 2 style type name, e.g. ``"sensor_msgs/msg/Image"``.
            msg: The message object.
            stamp_ns: Log time in nanoseconds.

        Raises:
            RecordingContentError: Unknown type, the topic already carries another type, bad stamp, or
                the message does not serialize as ``msgtype``.
            RecordingFormatError: The writer is closed or the underlying writer failed.
        """
        sink = self._check_topic(topic, msgtype)
        stamp_ns = _stamp(topic, stamp_ns)
        try:
            data = self._serialize(msg, msgtype)
        except Exception as err:  # generated serializers raise struct/Type/Attribute/ValueError alike
            text = f"{topic}: message does not serialize as {msgtype}: {type(err).__name__}: {err}"
            raise RecordingContentError(text) from err
        try:
            # Connections are created on first use so that a recording holds only the topics it got.
            if topic not in self._topics:
                sink.add_topic(topic, msgtype, latched=topic in _LATCHED_TOPICS)
                self._topics[topic] = _Topic(msgtype)
            sink.write(topic, stamp_ns, data)
        except (OSError, Bag1WriterError, Bag2WriterError) as err:
            text = f"{self._path}: could not write a message on {topic}: {err}"
            raise RecordingFormatError(text) from err
        self._topics[topic].count += 1

    def _check_topic(self, topic: str, msgtype: str) -> _Sink:
        if self._sink is None:
            msg = f"{self._path}: writer is closed; cannot write {topic}"
            raise RecordingFormatError(msg)
        if msgtype not in self._typestore.types:
            msg = f"{topic}: unknown message type {msgtype!r}; register it in writer.typestore first"
            raise RecordingContentError(msg)
        if (known := self._topics.get(topic)) is not None and known.msgtype != msgtype:
            msg = f"{topic}: topic carries {known.msgtype}; cannot write a {msgtype}"
            raise RecordingContentError(msg)
        return self._sink

    def write_depth(
        self,
        topic: str,
        stamp_ns: int,
        depth: np.ndarray,
        *,
        frame_id: str,
        encoding: str = "16UC1",
        compressed: bool = False,
    ) -> None:
        """Write a depth frame as ``sensor_msgs/Image``, or ``sensor_msgs/CompressedImage`` if compressed.

        Compressed frames follow ``compressed_depth_image_transport``: format ``"<encoding>;
        compressedDepth png"``, data = 12-byte ConfigHeader + 16-bit PNG. 16-bit frames are stored
        losslessly (upstream's 10 m cut-off is not applied); 32FC1 frames are inverse-depth quantized
        with the publisher's defaults, exactly as upstream (lossy, invalid or far pixels become 0).

        Args:
            topic: Topic name.
            stamp_ns: Header stamp and log time in nanoseconds.
            depth: HxW array, uint16 for ``16UC1``/``mono16``, float32 (metres) for ``32FC1``.
            frame_id: Header frame id (the optical frame).
            encoding: ``16UC1``, ``mono16`` or ``32FC1``.
            compressed: Write a compressedDepth PNG message instead of a raw image.

        Raises:
            RecordingContentError: Unknown encoding or the array does not match it.
            RecordingFormatError: See :meth:`write`.
        """
        pixels = _depth_pixels(topic, depth, encoding)
        header = self._header(topic, stamp_ns, frame_id)
        if compressed:
            data = _compressed_depth(pixels)
            msg = self._msg(
                "sensor_msgs/msg/CompressedImage",
                header=header,
                format=f"{encoding}; compressedDepth png",
                data=data,
            )
            self.write(topic, "sensor_msgs/msg/CompressedImage", msg, stamp_ns)
            return
        height, width = pixels.shape
        msg = self._msg(
            "sensor_msgs/msg/Image",
            header=header,
            height=height,
            width=width,
            encoding=encoding,
            is_bigendian=0,
            step=width * pixels.itemsize,
            data=pixels.reshape(-1).view(np.uint8),
        )
        self.write(topic, "sensor_msgs/msg/Image", msg, stamp_ns)

    def write_camera_info(
        self,
        topic: str,
        stamp_ns: int,
        *,
        width: int,
        height: int,
        K: np.ndarray,
        D: Sequence[float],
        distortion_model: str = "plumb_bob",
        frame_id: str,
    ) -> None:
        """Write ``sensor_msgs/CameraInfo`` of an unrectified camera: R = I, P = [K | 0].

        Args:
            topic: Topic name.
            stamp_ns: Header stamp and log time in nanoseconds.
            width: Image width in pixels.
            height: Image height in pixels.
            K: 3x3 camera matrix (or its 9 row-major values).
            D: Distortion coefficients of ``distortion_model``.
            distortion_model: E.g. ``plumb_bob``, ``rational_polynomial``, ``equidistant``.
            frame_id: Header frame id (the optical frame).

        Raises:
            RecordingContentError: K is not 3x3 finite.
            RecordingFormatError: See :meth:`write`.
        """
        k = np.asarray(K, dtype=np.float64)
        if k.size != 9 or not np.isfinite(k).all():
            text = f"{topic}: K must be a finite 3x3 matrix, got shape {k.shape}"
            raise RecordingContentError(text)
        k = k.reshape(3, 3)
        msg = camera_info(
            self._msg,
            self._header(topic, stamp_ns, frame_id),
            width,
            height,
            k,
            np.asarray(D, dtype=np.float64),
            distortion_model,
        )
        self.write(topic, "sensor_msgs/msg/CameraInfo", msg, stamp_ns)

    def write_joint_state(
        self, topic: str, stamp_ns: int, names: Sequence[str], positions: Sequence[float]
    ) -> None:
        """Write ``sensor_msgs/JointState`` with positions only (empty velocity and effort).

        Args:
            topic: Topic name, usually ``/joint_states``.
            stamp_ns: Header stamp and log time in nanoseconds.
            names: Joint names.
            positions: Joint positions (rad or m), one per name.

        Raises:
            RecordingContentError: Names and positions differ in length.
            RecordingFormatError: See :meth:`write`.
        """
        position = np.asarray(positions, dtype=np.float64).reshape(-1)
        if len(names) != position.size:
            text = f"{topic}: {len(names)} joint names but {position.size} positions; expected one per name"
            raise RecordingContentError(text)
        msg = self._msg(
            "sensor_msgs/msg/JointState",
            header=self._header(topic, stamp_ns, ""),
            name=list(names),
            position=position,
            velocity=np.zeros(0),
            effort=np.zeros(0),
        )
        self.write(topic, "sensor_msgs/msg/JointState", msg, stamp_ns)

    def write_tf(
        self, stamp_ns: int, transforms: Sequence[tuple[str, str, np.ndarray]], *, static: bool
    ) -> None:
        """Write ``tf2_msgs/TFMessage`` on ``/tf_static`` (latched / transient local) or ``/tf``.

        Args:
            stamp_ns: Stamp of every transform and log time in nanoseconds.
            transforms: ``(parent_frame, child_frame, parent_T_child)`` with a 4x4 rigid transform.
            static: Write to ``/tf_static`` instead of ``/tf``.

        Raises:
            RecordingContentError: A transform is not a finite rigid 4x4 matrix.
            RecordingFormatError: See :meth:`write`.
        """
        topic = "/tf_static" if static else "/tf"
        stamped = [self._transform_stamped(topic, stamp_ns, *item) for item in transforms]
        self.write(
            topic, "tf2_msgs/msg/TFMessage", self._msg("tf2_msgs/msg/TFMessage", transforms=stamped), stamp_ns
        )

    def _transform_stamped(
        self, topic: str, stamp_ns: int, parent: str, child: str, matrix: np.ndarray
    ) -> object:
        rotation, translation = _rigid_parts(topic, parent, child, matrix)
        x, y, z, w = (float(v) for v in Rotation.from_matrix(rotation).as_quat())
        tx, ty, tz = (float(v) for v in translation)
        transform = self._msg(
            "geometry_msgs/msg/Transform",
            translation=self._msg("geometry_msgs/msg/Vector3", x=tx, y=ty, z=tz),
            rotation=self._msg("geometry_msgs/msg/Quaternion", x=x, y=y, z=z, w=w),
        )
        header = self._header(topic, stamp_ns, parent)
        return self._msg(
            "geometry_msgs/msg/TransformStamped", header=header, child_frame_id=child, transform=transform
        )

    def write_string(self, topic: str, stamp_ns: int, text: str) -> None:
        """Write ``std_msgs/String`` (e.g. ``/robot_description``, latched / transient local).

        Args:
            topic: Topic name.
            stamp_ns: Log time in nanoseconds.
            text: The string.

        Raises:
            RecordingFormatError: See :meth:`write`.
        """
        self.write(topic, "std_msgs/msg/String", self._msg("std_msgs/msg/String", data=text), stamp_ns)

    def write_float32(self, topic: str, stamp_ns: int, value: float) -> None:
        """Write ``std_msgs/Float32``.

        Args:
            topic: Topic name.
            stamp_ns: Log time in nanoseconds.
            value: The value (stored as float32).

        Raises:
            RecordingFormatError: See :meth:`write`.
        """
        self.write(
            topic, "std_msgs/msg/Float32", self._msg("std_msgs/msg/Float32", data=float(value)), stamp_ns
        )

    def _header(self, topic: str, stamp_ns: int, frame_id: str) -> object:
        sec, nanosec = divmod(_stamp(topic, stamp_ns), 10**9)
        stamp = self._msg("builtin_interfaces/msg/Time", sec=sec, nanosec=nanosec)
        if not self._ros1:
            return self._msg("std_msgs/msg/Header", stamp=stamp, frame_id=frame_id)
        known = self._topics.get(topic)
        seq = 0 if known is None else known.count
        return self._msg("std_msgs/msg/Header", seq=seq, stamp=stamp, frame_id=frame_id)

    def _msg(self, msgtype: str, **fields: Any) -> object:
        """Build a message, matching field names case-insensitively (ROS 1 ``K`` is ROS 2 ``k``)."""
        if msgtype not in self._field_names:
            fielddefs = self._typestore.fielddefs[msgtype][1]
            self._field_names[msgtype] = {name.lower(): name for name, _ in fielddefs}
        names = self._field_names[msgtype]
        return self._typestore.types[msgtype](**{names[key.lower()]: value for key, value in fields.items()})


def _make_typestore(*, ros1: bool) -> Typestore:
    if not ros1:
        return get_typestore(Stores.ROS2_HUMBLE)
    typestore = get_typestore(Stores.ROS1_NOETIC)
    typestore.register(get_types_from_msg(_TF_MESSAGE_ROS1, "tf2_msgs/msg/TFMessage"))
    return typestore


def _stamp(topic: str, stamp_ns: int) -> int:
    """Validate a stamp and make it a Python int (numpy integers break the rosbag2 metadata YAML)."""
    # ROS 1 time has an unsigned 32-bit second field, ROS 2 a signed one; both fit below 2**31 s.
    if (
        isinstance(stamp_ns, bool)
        or not isinstance(stamp_ns, int | np.integer)
        or not 0 <= stamp_ns < 2**31 * 10**9
    ):
        msg = f"{topic}: stamp must be integer nanoseconds in [0, 2**31 s), got {stamp_ns!r}"
        raise RecordingContentError(msg)
    return int(stamp_ns)


def _depth_pixels(topic: str, depth: np.ndarray, encoding: str) -> NDArray[np.generic]:
    """Return ``depth`` as a C-contiguous little-endian HxW array of the encoding's type."""
    if encoding not in _DEPTH_DTYPES:
        msg = f"{topic}: unsupported depth encoding {encoding!r}; expected one of {', '.join(_DEPTH_DTYPES)}"
        raise RecordingContentError(msg)
    dtype = _DEPTH_DTYPES[encoding]
    if depth.ndim != 2 or depth.dtype.kind != dtype.kind or depth.dtype.itemsize != dtype.itemsize:
        msg = f"{topic}: {encoding} needs a {dtype.name} HxW array, got {depth.dtype} {depth.shape}"
        raise RecordingContentError(msg)
    return np.ascontiguousarray(depth, dtype=dtype)


def _compressed_depth(pixels: NDArray[np.generic]) -> NDArray[np.uint8]:
    """ConfigHeader + PNG of a depth frame, as compressed_depth_image_transport encodes it."""
    if pixels.dtype.kind == "f":
        quant_a, quant_b, pixels = _inverse_depth(pixels.astype(np.float32))
        config = _CONFIG_HEADER.pack(_INV_DEPTH, quant_a, quant_b)
    else:
        config = _CONFIG_HEADER.pack(_INV_DEPTH, 0.0, 0.0)
    png = io.BytesIO()
    # Pillow maps little-endian uint16 to mode "I;16" and writes a 16-bit grayscale PNG.
    Image.fromarray(np.ascontiguousarray(pixels, dtype="<u2")).save(png, format="PNG")
    return np.frombuffer(config + png.getvalue(), dtype=np.uint8)


def _inverse_depth(depth: NDArray[np.float32]) -> tuple[float, float, NDArray[np.uint16]]:
    """Quantize metres to inverse depth: q = A / z + B, with upstream's float32 arithmetic.

    Decoding is ``z = A / (q - B)``; 0 marks invalid. Upstream leaves 0, negative and NaN depths and
    depths closer than A / (65535 - B) (0.152 m) to undefined float-to-ushort casts; here they become 0
    (non-positive, NaN, beyond depth_max) or saturate at 65535 (too close).
    """
    z0 = np.float32(COMPRESSED_DEPTH_QUANTIZATION)
    quant_a = z0 * (z0 + np.float32(1.0))
    quant_b = np.float32(1.0) - quant_a / np.float32(COMPRESSED_DEPTH_MAX_M)
    valid = np.isfinite(depth) & (depth > 0) & (depth < np.float32(COMPRESSED_DEPTH_MAX_M))
    with np.errstate(divide="ignore", invalid="ignore"):
        quantized = np.where(valid, quant_a / depth + quant_b, 0.0).astype(np.float32)
    # C++ float -> unsigned short truncates toward zero.
    return float(quant_a), float(quant_b), np.clip(np.trunc(quantized), 0, 65535).astype(np.uint16)


def _rigid_parts(
    topic: str, parent: str, child: str, matrix: np.ndarray
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Split a 4x4 rigid transform into rotation and translation, rejecting non-rigid input."""
    m = np.asarray(matrix, dtype=np.float64)
    ok = m.shape == (4, 4) and bool(np.isfinite(m).all())
    if ok:
        rotation = m[:3, :3]
        ok = (
            np.allclose(rotation.T @ rotation, np.eye(3), atol=1e-6)
            and np.linalg.det(rotation) > 0
            and np.allclose(m[3], [0.0, 0.0, 0.0, 1.0])
        )
    if not ok:
        msg = f"{topic}: {parent} -> {child} must be a finite rigid 4x4 transform, got {m.shape}"
        raise RecordingContentError(msg)
    return m[:3, :3], m[:3, 3]
