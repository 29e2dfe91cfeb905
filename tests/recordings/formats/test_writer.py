"""RecordingWriter: every format round-trips through the readers ingest relies on."""

from __future__ import annotations

import io
import struct
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, NamedTuple, cast

import numpy as np
import pytest
from factory import (
    OPTICAL_FRAME,
    STREAM_INFO_TYPE,
    depth_frame,
    joint_positions,
    write_realsense_viewer_bag,
    write_scan,
)
from mcap.reader import make_reader
from mcap_ros1.decoder import DecoderFactory as Ros1DecoderFactory
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory
from PIL import Image
from rosbags.highlevel import AnyReader
from rosbags.interfaces import QosDurability
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.msg import normalize_msgtype
from scipy.spatial.transform import Rotation

from cellscan.recordings.errors import RecordingError
from cellscan.recordings.formats.errors import RecordingContentError, RecordingFormatError
from cellscan.recordings.formats.writer import RecordingWriter

if TYPE_CHECKING:
    from factory import ScanTruth

    from cellscan.recordings.formats.writer import Compression, Format

FORMATS: tuple[Format, ...] = ("ros1", "ros2-mcap", "ros2-sqlite3", "mcap-ros1", "mcap-ros2")
ROS1_FORMATS = ("ros1", "mcap-ros1")
# md5sums of the upstream ROS 1 definitions (what rosbag record writes into connection headers).
ROS1_MD5 = {
    "sensor_msgs/msg/Image": "060021388200f6f0f447d0fcd9c64743",
    "sensor_msgs/msg/CameraInfo": "c9a58c1b0b154e0e6da7578cb991d214",
    "sensor_msgs/msg/JointState": "3066dcd76a6cfaef579bd0f34173e9fd",
    "tf2_msgs/msg/TFMessage": "94810edda583a504dfda3829e70d7eec",
    "std_msgs/msg/String": "992ce8a1687cec8c8bd883ec73ca41d1",
}


class Record(NamedTuple):
    topic: str
    msgtype: str
    log_ns: int
    msg: Any


def target(tmp_path: Path, fmt: str, name: str = "rec") -> Path:
    return tmp_path / {"ros1": f"{name}.bag", "mcap-ros1": f"{name}.mcap", "mcap-ros2": f"{name}.mcap"}.get(
        fmt, name
    )


def read_rosbags(path: Path, fmt: str) -> list[Record]:
    """Deserialize with rosbags, as ingest does: AnyReader, or schema-registered types for mcap-ros1."""
    if fmt == "mcap-ros1":  # rosbags' reader does not take ros1msg schemas; ingest registers them itself
        return read_mcap_ros1_with_rosbags(path)
    with AnyReader([path]) as reader:
        return [
            Record(c.topic, c.msgtype, t, reader.deserialize(raw, c.msgtype))
            for c, t, raw in reader.messages()
        ]


def read_mcap_ros1_with_rosbags(path: Path) -> list[Record]:
    typestore = get_typestore(Stores.EMPTY)
    with path.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        assert summary is not None
        for schema in summary.schemas.values():
            assert schema.encoding == "ros1msg"
            typestore.register(get_types_from_msg(schema.data.decode(), normalize_msgtype(schema.name)))
        records = []
        for message_schema, channel, message in reader.iter_messages():
            assert message_schema is not None
            msgtype = normalize_msgtype(message_schema.name)
            msg = typestore.deserialize_ros1(message.data, msgtype)
            records.append(Record(channel.topic, msgtype, message.log_time, msg))
    return records


def on_topic(records: list[Record], topic: str) -> list[Record]:
    return [r for r in records if r.topic == topic]


def field(msg: Any, name: str) -> Any:
    """ROS 1 CameraInfo spells K, D, R, P in upper case, ROS 2 in lower case."""
    return getattr(msg, name) if hasattr(msg, name) else getattr(msg, name.upper())


def stamp_ns(stamp: Any) -> int:
    if hasattr(stamp, "nanosec"):
        return int(stamp.sec) * 10**9 + int(stamp.nanosec)
    return int(stamp.secs) * 10**9 + int(stamp.nsecs)  # genpy-style time from mcap_ros1


def image_array(msg: Any, dtype: str) -> np.ndarray:
    return np.frombuffer(bytes(msg.data), dtype=dtype).reshape(msg.height, msg.width)


def check_frames(records: list[Record], truth: ScanTruth, fmt: str) -> None:
    frames = on_topic(records, truth.depth_topic)
    assert [r.log_ns for r in frames] == truth.frame_stamps_ns
    dtype = "<f4" if truth.encoding == "32FC1" else "<u2"
    for index, (record, expected) in enumerate(zip(frames, truth.frames, strict=True)):
        msg = record.msg
        assert record.msgtype == "sensor_msgs/msg/Image"
        assert stamp_ns(msg.header.stamp) == record.log_ns
        assert msg.header.frame_id == OPTICAL_FRAME
        assert (msg.encoding, msg.is_bigendian, msg.step) == (
            truth.encoding,
            0,
            truth.width * expected.itemsize,
        )
        assert image_array(msg, dtype).tobytes() == expected.tobytes()  # bit-exact
        if fmt in ROS1_FORMATS:
            assert msg.header.seq == index


def check_camera_info(records: list[Record], truth: ScanTruth) -> None:
    infos = on_topic(records, truth.info_topic)
    assert [r.log_ns for r in infos] == truth.frame_stamps_ns
    for record in infos:
        msg = record.msg
        assert (msg.width, msg.height, msg.distortion_model) == (truth.width, truth.height, "plumb_bob")
        np.testing.assert_array_equal(np.reshape(field(msg, "k"), (3, 3)), truth.K)
        np.testing.assert_array_equal(field(msg, "d"), truth.D)
        np.testing.assert_array_equal(field(msg, "r"), np.eye(3).reshape(-1))
        np.testing.assert_array_equal(np.reshape(field(msg, "p"), (3, 4))[:, :3], truth.K)
        assert stamp_ns(msg.header.stamp) == record.log_ns


def check_joints(records: list[Record], truth: ScanTruth) -> None:
    joints = on_topic(records, "/joint_states")
    assert [r.log_ns for r in joints] == truth.joint_stamps_ns
    for record, expected in zip(joints, truth.joint_positions, strict=True):
        assert tuple(record.msg.name) == truth.joint_names
        np.testing.assert_array_equal(record.msg.position, expected)
        assert stamp_ns(record.msg.header.stamp) == record.log_ns


def matrix_of(transform: Any) -> np.ndarray:
    q, t = transform.rotation, transform.translation
    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    matrix[:3, 3] = [t.x, t.y, t.z]
    return matrix


def check_tf_static(records: list[Record], truth: ScanTruth) -> None:
    (record,) = on_topic(records, "/tf_static")
    assert record.msgtype == "tf2_msgs/msg/TFMessage"
    assert record.log_ns == truth.joint_stamps_ns[0]
    got = [(s.header.frame_id, s.child_frame_id, matrix_of(s.transform)) for s in record.msg.transforms]
    assert [g[:2] for g in got] == [e[:2] for e in truth.static_transforms]
    for (_, _, matrix), (_, _, expected) in zip(got, truth.static_transforms, strict=True):
        np.testing.assert_allclose(matrix, expected, rtol=0, atol=1e-12)
    assert all(stamp_ns(s.header.stamp) == record.log_ns for s in record.msg.transforms)


@pytest.mark.parametrize("fmt", FORMATS)
def test_scan_round_trips(tmp_path: Path, fmt: Format) -> None:
    truth = write_scan(target(tmp_path, fmt), fmt, with_robot_description=True)
    records = read_rosbags(truth.path, fmt)
    check_frames(records, truth, fmt)
    check_camera_info(records, truth)
    check_joints(records, truth)
    check_tf_static(records, truth)
    (description,) = on_topic(records, "/robot_description")
    assert description.msg.data == truth.robot_description
    assert [r.log_ns for r in records] == sorted(r.log_ns for r in records)


@pytest.mark.parametrize("fmt", ["ros1", "ros2-mcap", "mcap-ros2"])
@pytest.mark.parametrize("encoding", ["32FC1", "mono16"])
def test_other_depth_encodings_round_trip(tmp_path: Path, fmt: Format, encoding: str) -> None:
    truth = write_scan(target(tmp_path, fmt), fmt, encoding=encoding, n_frames=2, with_tf_static=False)
    records = read_rosbags(truth.path, fmt)
    check_frames(records, truth, fmt)
    assert not on_topic(records, "/tf_static")


@pytest.mark.parametrize(
    ("fmt", "factory"), [("mcap-ros1", Ros1DecoderFactory), ("mcap-ros2", Ros2DecoderFactory)]
)
def test_mcap_library_decodes(tmp_path: Path, fmt: Format, factory: type) -> None:
    truth = write_scan(target(tmp_path, fmt), fmt, with_robot_description=True)
    ros_version = fmt[-1]
    with truth.path.open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[factory()])
        assert reader.get_header().profile == f"ros{ros_version}"
        decoded = list(reader.iter_decoded_messages())
    assert len(decoded) == 2 + 2 * len(truth.frame_stamps_ns) + len(truth.joint_stamps_ns)
    for schema, channel, _, _ in decoded:
        assert schema is not None
        assert (schema.encoding, channel.message_encoding) == (
            ("ros1msg", "ros1") if ros_version == "1" else ("ros2msg", "cdr")
        )
        assert "/msg/" not in schema.name if ros_version == "1" else "/msg/" in schema.name
    images = [(m, d) for _, c, m, d in decoded if c.topic == truth.depth_topic]
    for (message, msg), expected, stamp in zip(images, truth.frames, truth.frame_stamps_ns, strict=True):
        assert message.log_time == message.publish_time == stamp == stamp_ns(msg.header.stamp)
        assert bytes(msg.data) == expected.tobytes()
    (tf,) = [d for _, c, _, d in decoded if c.topic == "/tf_static"]
    np.testing.assert_allclose(
        matrix_of(tf.transforms[0].transform), truth.static_transforms[0][2], atol=1e-12
    )


def test_mcap_ros2_is_readable_by_rosbags_anyreader(tmp_path: Path) -> None:
    truth = write_scan(tmp_path / "scan.mcap", "mcap-ros2", n_frames=2)
    with AnyReader([truth.path]) as reader:
        assert {c.topic: c.msgtype for c in reader.connections}[truth.depth_topic] == "sensor_msgs/msg/Image"


def decode_compressed_depth(data: bytes) -> tuple[tuple[int, float, float], np.ndarray]:
    config = struct.unpack("<iff", data[:12])
    with Image.open(io.BytesIO(data[12:])) as png:
        assert png.format == "PNG"
        assert png.mode == "I;16"
        return config, np.asarray(png)


@pytest.mark.parametrize("fmt", FORMATS)
def test_compressed_depth_png_decodes_to_the_same_frame(tmp_path: Path, fmt: Format) -> None:
    truth = write_scan(target(tmp_path, fmt), fmt, compressed=True, n_frames=3)
    frames = on_topic(read_rosbags(truth.path, fmt), truth.depth_topic)
    assert len(frames) == 3
    for record, expected in zip(frames, truth.frames, strict=True):
        assert record.msgtype == "sensor_msgs/msg/CompressedImage"
        assert record.msg.format == "16UC1; compressedDepth png"
        assert stamp_ns(record.msg.header.stamp) == record.log_ns
        config, pixels = decode_compressed_depth(bytes(record.msg.data))
        assert config == (0, 0.0, 0.0)  # INV_DEPTH with zero parameters, as upstream writes 16-bit frames
        assert pixels.dtype == np.uint16
        np.testing.assert_array_equal(pixels, expected)


def test_compressed_32fc1_uses_upstream_inverse_depth_quantization(tmp_path: Path) -> None:
    depth = depth_frame(np.random.default_rng(3), 32, 24, "32FC1")
    depth[0, :3] = [np.nan, np.inf, 12.0]  # invalid and beyond depth_max: stored as 0, decoded as NaN
    path = tmp_path / "f.bag"
    with RecordingWriter(path, "ros1") as writer:
        writer.write_depth("/depth", 1, depth, frame_id="cam", encoding="32FC1", compressed=True)
    (record,) = read_rosbags(path, "ros1")
    assert record.msg.format == "32FC1; compressedDepth png"
    (fmt_id, quant_a, quant_b), quantized = decode_compressed_depth(bytes(record.msg.data))
    assert (fmt_id, quant_a, quant_b) == (0, 10100.0, -1009.0)  # depth_quantization 100, depth_max 10 m
    valid = quantized > 0
    assert not valid[0, :3].any()
    assert np.array_equal(valid, np.isfinite(depth) & (depth > 0) & (depth < 10))
    decoded = np.float32(quant_a) / (quantized[valid].astype(np.float32) - np.float32(quant_b))
    step = depth[valid].astype(np.float64) ** 2 / quant_a  # one quantization level at that depth
    assert np.all(np.abs(decoded - depth[valid]) <= 1.01 * step + 1e-6)


def test_compressed_rejects_encodings_it_cannot_store(tmp_path: Path) -> None:
    with RecordingWriter(tmp_path / "r.bag", "ros1") as writer:
        with pytest.raises(RecordingContentError, match="/depth: unsupported depth encoding 'rgb8'"):
            writer.write_depth("/depth", 1, np.zeros((2, 2), np.uint16), frame_id="c", encoding="rgb8")
        with pytest.raises(RecordingContentError, match="/depth: 16UC1 needs a uint16 HxW array"):
            writer.write_depth("/depth", 1, np.zeros((2, 2), np.float32), frame_id="c", compressed=True)


@pytest.mark.parametrize("compression", ["lz4", "bz2"])
def test_ros1_chunk_compression(tmp_path: Path, compression: Compression) -> None:
    truth = write_scan(tmp_path / "c.bag", "ros1", compression=compression)
    assert f"compression={compression}".encode() in truth.path.read_bytes()
    check_frames(read_rosbags(truth.path, "ros1"), truth, "ros1")


@pytest.mark.parametrize("fmt", ["mcap-ros1", "mcap-ros2"])
@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_mcap_chunk_compression(tmp_path: Path, fmt: Format, compression: Compression) -> None:
    truth = write_scan(target(tmp_path, fmt), fmt, compression=compression)
    with truth.path.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    chunks = summary.chunk_indexes
    assert chunks
    assert {c.compression for c in chunks} == {"" if compression == "none" else compression}
    check_frames(read_rosbags(truth.path, fmt), truth, fmt)


@pytest.mark.parametrize(
    ("fmt", "compression"),
    [("ros1", "zstd"), ("ros2-mcap", "zstd"), ("ros2-sqlite3", "lz4"), ("mcap-ros2", "bz2")],
)
def test_rejects_compression_the_format_does_not_offer(
    tmp_path: Path, fmt: Format, compression: Compression
) -> None:
    path = target(tmp_path, fmt)
    with pytest.raises(RecordingFormatError, match=f"{fmt} does not offer '{compression}' compression"):
        RecordingWriter(path, fmt, compression=compression)
    assert not path.exists()


def test_rejects_unknown_format(tmp_path: Path) -> None:
    with pytest.raises(RecordingFormatError, match="unknown recording format 'ros3'"):
        RecordingWriter(tmp_path / "x", cast("Format", "ros3"))


@pytest.mark.parametrize("fmt", FORMATS)
def test_refuses_to_overwrite(tmp_path: Path, fmt: Format) -> None:
    path = target(tmp_path, fmt)
    path.write_bytes(b"precious")
    with pytest.raises(RecordingError, match=r"already exists; refusing to overwrite") as info:
        RecordingWriter(path, fmt)
    assert str(info.value) == f"{path}: already exists; refusing to overwrite"
    assert path.read_bytes() == b"precious"


@pytest.mark.parametrize("fmt", FORMATS)
def test_exception_inside_with_still_leaves_a_readable_recording(tmp_path: Path, fmt: Format) -> None:
    path = target(tmp_path, fmt)
    with pytest.raises(RuntimeError, match="robot stopped"), RecordingWriter(path, fmt) as writer:
        for i in range(3):
            writer.write_joint_state("/joint_states", 10**9 + i, ["a", "b"], [0.1 * i, 0.2])
        raise RuntimeError("robot stopped")
    records = read_rosbags(path, fmt)
    assert [r.log_ns for r in records] == [10**9, 10**9 + 1, 10**9 + 2]
    assert [float(r.msg.position[0]) for r in records] == [0.0, 0.1, 0.2]


def test_close_is_idempotent_and_writing_after_close_fails(tmp_path: Path) -> None:
    writer = RecordingWriter(tmp_path / "r.mcap", "mcap-ros2")
    writer.write_float32("/t", 5, 1.5)
    writer.close()
    writer.close()
    with pytest.raises(RecordingFormatError, match=r"r\.mcap: writer is closed; cannot write /t"):
        writer.write_float32("/t", 6, 2.5)
    (record,) = read_rosbags(tmp_path / "r.mcap", "mcap-ros2")
    assert record.msg.data == 1.5


def test_empty_recording_is_valid(tmp_path: Path) -> None:
    for fmt in FORMATS:
        with RecordingWriter(target(tmp_path, fmt, f"empty-{fmt}"), fmt):
            pass
        assert read_rosbags(target(tmp_path, fmt, f"empty-{fmt}"), fmt) == []


@pytest.mark.parametrize("fmt", ["ros1", "mcap-ros2"])
def test_content_errors_name_the_topic(tmp_path: Path, fmt: Format) -> None:
    with RecordingWriter(target(tmp_path, fmt), fmt) as writer:
        with pytest.raises(RecordingContentError, match="/joint_states: 2 joint names but 3 positions"):
            writer.write_joint_state("/joint_states", 1, ["a", "b"], [1.0, 2.0, 3.0])
        shear = np.eye(4)
        shear[0, 1] = 0.5
        with pytest.raises(RecordingContentError, match="/tf: tool0 -> cam must be a finite rigid 4x4"):
            writer.write_tf(1, [("tool0", "cam", shear)], static=False)
        with pytest.raises(RecordingContentError, match="/info: K must be a finite 3x3 matrix"):
            writer.write_camera_info("/info", 1, width=2, height=2, K=np.eye(2), D=[], frame_id="c")
        with pytest.raises(RecordingContentError, match="/x: stamp must be integer nanoseconds"):
            writer.write_float32("/x", -1, 1.0)
        with pytest.raises(RecordingContentError, match="/x: unknown message type 'my_msgs/msg/Nope'"):
            writer.write("/x", "my_msgs/msg/Nope", object(), 1)
        writer.write_float32("/x", 1, 1.0)
        with pytest.raises(RecordingContentError, match="/x: topic carries std_msgs/msg/Float32"):
            writer.write_string("/x", 2, "text")
        with pytest.raises(
            RecordingContentError, match="/y: message does not serialize as std_msgs/msg/String"
        ):
            writer.write(
                "/y", "std_msgs/msg/String", writer.typestore.types["std_msgs/msg/Float32"](data=1.0), 1
            )
    # Failed writes leave no trace: only the one good message, and no empty /y connection.
    assert [(r.topic, r.msg.data) for r in read_rosbags(target(tmp_path, fmt), fmt)] == [("/x", 1.0)]


@pytest.mark.parametrize("fmt", ["ros1", "ros2-sqlite3"])
def test_generic_write_of_any_typestore_message(tmp_path: Path, fmt: Format) -> None:
    path = target(tmp_path, fmt)
    with RecordingWriter(path, fmt) as writer:
        types = writer.typestore.types
        point = types["geometry_msgs/msg/Point"](x=1.0, y=2.0, z=3.0)
        writer.write("/tool/point", "geometry_msgs/msg/Point", point, 42)
    (record,) = read_rosbags(path, fmt)
    assert (record.topic, record.msgtype, record.log_ns) == ("/tool/point", "geometry_msgs/msg/Point", 42)
    assert (record.msg.x, record.msg.y, record.msg.z) == (1.0, 2.0, 3.0)


def test_ros1_connections_match_upstream_definitions(tmp_path: Path) -> None:
    truth = write_scan(tmp_path / "s.bag", "ros1", with_robot_description=True)
    with AnyReader([truth.path]) as reader:
        connections = {c.topic: c for c in reader.connections}
    for connection in connections.values():
        assert connection.digest == ROS1_MD5[connection.msgtype]
    latched = {topic for topic, c in connections.items() if getattr(c.ext, "latching", None) == 1}
    assert latched == {"/tf_static", "/robot_description"}


@pytest.mark.parametrize("fmt", ["ros2-mcap", "ros2-sqlite3", "mcap-ros2"])
def test_ros2_latched_topics_are_transient_local(tmp_path: Path, fmt: Format) -> None:
    truth = write_scan(target(tmp_path, fmt), fmt, n_frames=1, with_robot_description=True)
    with AnyReader([truth.path]) as reader:
        qos = {c.topic: getattr(c.ext, "offered_qos_profiles", []) for c in reader.connections}
    durability = {topic: profiles[0].durability for topic, profiles in qos.items()}
    assert (
        durability.pop("/tf_static") == durability.pop("/robot_description") == QosDurability.TRANSIENT_LOCAL
    )
    assert set(durability.values()) == {QosDurability.VOLATILE}


def disk_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*")) if path.is_dir() else path.stat().st_size


@pytest.mark.parametrize("fmt", FORMATS)
def test_messages_reach_disk_before_close(tmp_path: Path, fmt: Format) -> None:
    path = target(tmp_path, fmt)
    frame = np.random.default_rng(0).integers(0, 65535, (256, 256), dtype=np.uint16)  # 128 KiB
    with RecordingWriter(path, fmt) as writer:
        for i in range(48):  # 6 MiB: several 1 MiB chunks, more than sqlite's default 2 MiB page cache
            writer.write_depth("/depth", 10**9 + i, frame, frame_id="cam")
        assert disk_bytes(path) > 3 * 2**20


def test_write_scan_timing_and_motion(tmp_path: Path) -> None:
    truth = write_scan(tmp_path / "s", "ros2-mcap", n_frames=4, fps=10.0, joint_rate=50.0)
    assert np.diff(truth.frame_stamps_ns).tolist() == [100_000_000] * 3
    assert truth.joint_stamps_ns[0] == truth.frame_stamps_ns[0] - 100_000_000
    assert truth.joint_stamps_ns[-1] == truth.frame_stamps_ns[-1] + 100_000_000
    uneven = write_scan(tmp_path / "u", "ros2-mcap", n_frames=5, fps=30.0, joint_rate=100.0)
    assert uneven.joint_stamps_ns[0] == uneven.frame_stamps_ns[0] - 100_000_000
    assert 0 <= uneven.joint_stamps_ns[-1] - (uneven.frame_stamps_ns[-1] + 100_000_000) < 10_000_000
    assert set(np.diff(uneven.joint_stamps_ns).tolist()) == {10_000_000}
    t = (truth.joint_stamps_ns[7] - truth.frame_stamps_ns[0]) / 1e9
    np.testing.assert_allclose(truth.joint_positions[7], joint_positions(6, t))
    depth_mm = truth.frames[0][truth.frames[0] > 0]
    assert depth_mm.min() >= 340 and depth_mm.max() <= 410
    assert (truth.frames[0] == 0).sum() >= 3
    rotation = truth.flange_T_camera[:3, :3]
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(truth.flange_T_camera[:3, 3], [0.05, 0.0, 0.08], atol=1e-12)
    optical = Rotation.from_matrix(truth.static_transforms[2][2][:3, :3]).as_quat()
    np.testing.assert_allclose(np.abs(optical), 0.5, atol=1e-12)  # REP 103: (-0.5, 0.5, -0.5, 0.5)
    np.testing.assert_allclose(optical * np.sign(optical[3]), [-0.5, 0.5, -0.5, 0.5], atol=1e-12)


@pytest.mark.parametrize("option_style", ["underscore", "space"])
def test_realsense_viewer_bag_layout(tmp_path: Path, option_style: Literal["underscore", "space"]) -> None:
    path = tmp_path / "rs.bag"
    truth = write_realsense_viewer_bag(path, option_style=option_style, camera_clock_start_ns=0)
    option = "Depth_Units" if option_style == "underscore" else "Depth Units"
    assert truth.depth_units_topic == f"/device_0/sensor_0/option/{option}/value"
    with AnyReader([truth.path]) as reader:
        digests = {c.msgtype: c.digest for c in reader.connections}
    records = read_rosbags(truth.path, "ros1")
    assert digests[STREAM_INFO_TYPE] == "311d7e24eac31bb87271d041bf70ff7d"  # same as librealsense's
    assert on_topic(records, "/file_version")[0].msg.data == 3
    (stream_info,) = on_topic(records, "/device_0/sensor_0/Depth_0/info")
    assert (stream_info.msg.fps, stream_info.msg.encoding) == (truth.fps, "mono16")
    (info,) = on_topic(records, "/device_0/sensor_0/Depth_0/info/camera_info")
    assert info.msg.distortion_model == "Brown Conrady"
    assert not np.any(info.msg.D)
    np.testing.assert_array_equal(info.msg.K.reshape(3, 3), truth.K)
    (units,) = on_topic(records, truth.depth_units_topic)
    assert units.msg.data == np.float32(truth.depth_units)
    images = on_topic(records, "/device_0/sensor_0/Depth_0/image/data")
    assert [r.log_ns for r in images] == truth.log_stamps_ns
    assert [stamp_ns(r.msg.header.stamp) for r in images] == truth.header_stamps_ns
    for record, expected in zip(images, truth.frames, strict=True):
        assert record.msg.encoding == "mono16"
        np.testing.assert_array_equal(image_array(record.msg, "<u2"), expected)
    metadata = on_topic(records, "/device_0/sensor_0/Depth_0/image/metadata")
    system_times = [float(r.msg.value) for r in metadata if r.msg.key == "system_time"]
    np.testing.assert_allclose(system_times, truth.system_times_ms, rtol=0, atol=1e-6)


def layout(path: Path) -> tuple[dict[str, tuple[str, str]], set[str]]:
    """Topics with type and md5sum, and the keys of the per-frame depth metadata."""
    with AnyReader([path]) as reader:
        topics = {c.topic: (c.msgtype, c.digest) for c in reader.connections}
        metadata = [c for c in reader.connections if c.topic.endswith("Depth_0/image/metadata")]
        keys = {reader.deserialize(raw, c.msgtype).key for c, _, raw in reader.messages(metadata)}  # type: ignore[attr-defined]
    return topics, keys


def test_realsense_viewer_bag_matches_the_real_layout(tmp_path: Path, real_data: Path) -> None:
    truth = write_realsense_viewer_bag(tmp_path / "rs.bag", option_style="space")
    real_bag = real_data / "librealsense_single_depth_color_640x480.bag"
    (our_topics, our_keys), (real_topics, real_keys) = layout(truth.path), layout(real_bag)
    assert our_topics.items() <= real_topics.items()
    assert our_keys <= real_keys


@pytest.mark.parametrize("fmt", FORMATS)
def test_numpy_integer_stamps_are_accepted(tmp_path: Path, fmt: Format) -> None:
    path = target(tmp_path, fmt)
    stamps = np.array([1_700_000_000_000_000_000, 1_700_000_000_010_000_000], dtype=np.int64)
    with RecordingWriter(path, fmt) as writer:
        for stamp in stamps:
            writer.write_joint_state("/joint_states", stamp, ["a"], [0.5])
    records = read_rosbags(path, fmt)
    assert [r.log_ns for r in records] == stamps.tolist()
    assert [stamp_ns(r.msg.header.stamp) for r in records] == stamps.tolist()
