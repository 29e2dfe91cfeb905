"""Ingest of recordings written in tmp_path: every format and encoding, and every bad-input case."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml  # type: ignore[import-untyped]
from factory import (
    DEPTH_TOPIC,
    FIRST_STAMP_NS,
    INFO_TOPIC,
    ScanTruth,
    minimal_urdf,
    write_realsense_viewer_bag,
    write_scan,
)

from cellscan.recordings.errors import RecordingError
from cellscan.recordings.formats.errors import RecordingFormatError
from cellscan.recordings.formats.topics import TopicOverrides
from cellscan.recordings.formats.writer import RecordingWriter
from cellscan.recordings.models.errors import RobotModelError
from cellscan.recordings.models.robot import RobotModel
from cellscan.stages.ingest import IngestSettings, IngestSummary, ingest, read_depth
from cellscan.stages.ingest.errors import IngestError

FORMATS = [
    ("ros1", "none", "scan.bag"),
    ("ros1", "lz4", "scan.bag"),
    ("ros1", "bz2", "scan.bag"),
    ("ros2-mcap", "none", "scan_bag"),
    ("ros2-sqlite3", "none", "scan_bag"),
    ("mcap-ros1", "lz4", "scan.mcap"),
    ("mcap-ros2", "zstd", "scan.mcap"),
]
K = np.array([[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]])


def run(
    path: Path, tmp_path: Path, settings: IngestSettings | None = None
) -> tuple[dict[str, list[dict[str, Any]]], IngestSummary]:
    out = tmp_path / "out"
    out.mkdir(exist_ok=True)
    summary = ingest(path, settings or IngestSettings(), out)
    tables = {
        name: pq.read_table(out / f"{name}.parquet").to_pylist()
        for name in ("frames", "camera", "joints", "poses")
    }
    return tables, summary


def expected_poses(truth: ScanTruth, robot: RobotModel, offset_ns: int = 0) -> np.ndarray:
    stamps = np.asarray(truth.joint_stamps_ns) - truth.joint_stamps_ns[0]
    at = np.asarray(truth.frame_stamps_ns) + offset_ns - truth.joint_stamps_ns[0]
    q = np.column_stack([np.interp(at, stamps, truth.joint_positions[:, j]) for j in range(6)])
    return robot.fk(q)


@pytest.mark.parametrize(("fmt", "compression", "name"), FORMATS, ids=[f"{f}-{c}" for f, c, _ in FORMATS])
def test_every_format_round_trips(tmp_path: Path, fmt: str, compression: str, name: str) -> None:
    truth = write_scan(tmp_path / name, fmt, compression=compression)  # type: ignore[arg-type]
    tables, summary = run(truth.path, tmp_path)
    frames = tables["frames"]
    assert [f["stamp_ns"] for f in frames] == truth.frame_stamps_ns
    for row, frame in zip(frames, truth.frames, strict=True):
        np.testing.assert_array_equal(read_depth(row), frame)
    camera = tables["camera"][0]
    assert (camera["fx"], camera["cx"], camera["cy"]) == (truth.K[0, 0], truth.K[0, 2], truth.K[1, 2])
    assert tuple(camera["distortion"]) == truth.D and camera["colmap_model"] == "FULL_OPENCV"
    assert camera["frame_id"] == "camera_depth_optical_frame" and camera["depth_scale"] == 0.001
    joints = tables["joints"]
    assert [j["stamp_ns"] for j in joints] == truth.joint_stamps_ns
    np.testing.assert_array_equal(
        [[j[f"joint_{i}"] for i in range(1, 7)] for j in joints], truth.joint_positions
    )
    robot = RobotModel.builtin()
    flange = np.array([p["base_T_flange"] for p in tables["poses"]]).reshape(-1, 4, 4)
    camera_T = np.array([p["base_T_camera"] for p in tables["poses"]]).reshape(-1, 4, 4)
    np.testing.assert_allclose(flange, expected_poses(truth, robot), atol=1e-12)
    np.testing.assert_allclose(camera_T, flange @ truth.flange_T_camera, atol=1e-12)
    assert summary.counts["hand_eye_source"] == "/tf_static tool0 -> camera_depth_optical_frame"
    assert summary.warnings == []


@pytest.mark.parametrize(
    ("encoding", "compressed"), [("16UC1", False), ("mono16", False), ("32FC1", False), ("16UC1", True)]
)
def test_every_depth_encoding(tmp_path: Path, encoding: str, compressed: bool) -> None:
    truth = write_scan(tmp_path / "scan.mcap", "mcap-ros2", encoding=encoding, compressed=compressed)
    tables, summary = run(truth.path, tmp_path)
    for row, frame in zip(tables["frames"], truth.frames, strict=True):
        np.testing.assert_array_equal(read_depth(row), frame)
    assert tables["frames"][0]["dtype"] == ("float32" if encoding == "32FC1" else "uint16")
    assert summary.counts["depth_scale"] == (1.0 if encoding == "32FC1" else 0.001)


@pytest.mark.parametrize("style", ["underscore", "space"])
def test_realsense_viewer_layout_both_option_spellings(tmp_path: Path, style: str) -> None:
    truth = write_realsense_viewer_bag(tmp_path / "rs.bag", option_style=style, depth_units=0.0001)  # type: ignore[arg-type]
    tables, summary = run(truth.path, tmp_path)
    assert summary.counts["depth_scale"] == pytest.approx(0.0001)
    assert summary.counts["depth_scale_source"] == truth.depth_units_topic
    assert [f["stamp_ns"] for f in tables["frames"]] == truth.header_stamps_ns  # camera clock, not bag time
    for row, frame in zip(tables["frames"], truth.frames, strict=True):
        np.testing.assert_array_equal(read_depth(row), frame)


def test_depth_scale_setting_wins(tmp_path: Path) -> None:
    truth = write_realsense_viewer_bag(tmp_path / "rs.bag")
    _, summary = run(truth.path, tmp_path, IngestSettings(depth_scale=0.00025))
    assert summary.counts["depth_scale"] == 0.00025 and summary.counts["depth_scale_source"] == "settings"


def test_robot_description_is_used_before_the_builtin(tmp_path: Path) -> None:
    names = [f"robot1_axis_{i}" for i in range(1, 7)]
    truth = write_scan(tmp_path / "s.mcap", "mcap-ros2", joint_names=names, with_robot_description=True)
    tables, summary = run(truth.path, tmp_path)
    robot = RobotModel.from_urdf_string(minimal_urdf(names))
    assert summary.counts["robot_model"] == "/robot_description of the recording"
    flange = np.array([p["base_T_flange"] for p in tables["poses"]]).reshape(-1, 4, 4)
    np.testing.assert_allclose(flange, expected_poses(truth, robot), atol=1e-12)


def test_urdf_setting_wins_over_robot_description(tmp_path: Path) -> None:
    names = [f"robot1_axis_{i}" for i in range(1, 7)]
    truth = write_scan(tmp_path / "s.mcap", "mcap-ros2", joint_names=names, with_robot_description=True)
    urdf = tmp_path / "r.urdf"
    urdf.write_text(minimal_urdf(names, name="other").replace('xyz="0 0 0.2"', 'xyz="0 0 0.3"'))
    tables, summary = run(truth.path, tmp_path, IngestSettings(urdf=urdf))
    assert summary.counts["robot_model"] == str(urdf)
    flange = np.array([p["base_T_flange"] for p in tables["poses"]]).reshape(-1, 4, 4)
    np.testing.assert_allclose(flange, expected_poses(truth, RobotModel.from_urdf_file(urdf)), atol=1e-12)


def test_hand_eye_setting_wins_over_tf_static(tmp_path: Path) -> None:
    truth = write_scan(tmp_path / "s.mcap", "mcap-ros2")
    hand_eye = np.eye(4)
    hand_eye[:3, 3] = [0.1, 0.2, 0.3]
    tables, summary = run(truth.path, tmp_path, IngestSettings(flange_T_camera=tuple(hand_eye.ravel())))
    flange = np.array([p["base_T_flange"] for p in tables["poses"]]).reshape(-1, 4, 4)
    camera_T = np.array([p["base_T_camera"] for p in tables["poses"]]).reshape(-1, 4, 4)
    np.testing.assert_allclose(camera_T, flange @ hand_eye, atol=1e-12)
    assert summary.counts["hand_eye_source"] == "settings"


def test_without_hand_eye_poses_hold_flange_only(tmp_path: Path) -> None:
    truth = write_scan(tmp_path / "s.mcap", "mcap-ros2", with_tf_static=False)
    tables, summary = run(truth.path, tmp_path)
    assert len(tables["poses"]) == 5 and all(p["base_T_camera"] is None for p in tables["poses"])
    assert any(w.startswith("no flange_T_camera") for w in summary.warnings)


def test_time_offset_shifts_the_pose_lookup(tmp_path: Path) -> None:
    truth = write_scan(tmp_path / "s.mcap", "mcap-ros2")
    tables, _ = run(truth.path, tmp_path, IngestSettings(time_offset_s=0.05))
    flange = np.array([p["base_T_flange"] for p in tables["poses"]]).reshape(-1, 4, 4)
    np.testing.assert_allclose(flange, expected_poses(truth, RobotModel.builtin(), 50_000_000), atol=1e-12)
    assert [p["robot_stamp_ns"] - p["stamp_ns"] for p in tables["poses"]] == [50_000_000] * 5


def test_frames_outside_joint_data_are_dropped_not_extrapolated(tmp_path: Path) -> None:
    truth = write_scan(tmp_path / "s.mcap", "mcap-ros2")
    tables, summary = run(
        truth.path, tmp_path, IngestSettings(time_offset_s=0.2)
    )  # pushes late frames past the end
    inside = [i for i, t in enumerate(truth.frame_stamps_ns) if t + 200_000_000 <= truth.joint_stamps_ns[-1]]
    assert 0 < len(inside) < 5
    assert summary.counts["frames_outside_joint_data"] == 5 - len(inside)
    assert [p["index"] for p in tables["poses"]] == inside
    assert any("outside the joint data" in w for w in summary.warnings)


# --- bad input -----------------------------------------------------------------------------------


def header_stamps(
    path: Path, stamps_s: list[float], frames: list[np.ndarray], *, fmt: str = "mcap-ros2"
) -> Path:
    with RecordingWriter(path, fmt) as w:  # type: ignore[arg-type]
        for t, frame in zip(stamps_s, frames, strict=True):
            stamp = FIRST_STAMP_NS + round(t * 1e9)
            w.write_camera_info(INFO_TOPIC, stamp, width=4, height=3, K=K, D=[0.0] * 5, frame_id="cam")
            w.write_depth(
                DEPTH_TOPIC,
                stamp,
                frame,
                frame_id="cam",
                encoding="32FC1" if frame.dtype.kind == "f" else "16UC1",
            )
    return path


def test_duplicate_non_monotonic_nan_and_zero_frames_are_counted_skips(tmp_path: Path) -> None:
    good = np.full((3, 4), 400, np.uint16)
    frames = [good, good, np.zeros((3, 4), np.uint16), good, good]
    # Log order = stamp order in the writer, so feed header stamps through the raw stamp: duplicates and a step back.
    path = tmp_path / "s.mcap"
    with RecordingWriter(path, "mcap-ros2") as w:
        for i, (t, frame) in enumerate(zip([0.1, 0.1, 0.2, 0.05, 0.3], frames, strict=True)):
            log = FIRST_STAMP_NS + i * 10_000_000
            w.write_camera_info(INFO_TOPIC, log, width=4, height=3, K=K, D=[0.0] * 5, frame_id="cam")
            msg = w.typestore.types["sensor_msgs/msg/Image"](
                header=w.typestore.types["std_msgs/msg/Header"](
                    stamp=w.typestore.types["builtin_interfaces/msg/Time"](
                        sec=1_700_000_000, nanosec=round(t * 1e9)
                    ),
                    frame_id="cam",
                ),
                height=3,
                width=4,
                encoding="16UC1",
                is_bigendian=0,
                step=8,
                data=frame.view(np.uint8).ravel(),
            )
            w.write(DEPTH_TOPIC, "sensor_msgs/msg/Image", msg, log)
    tables, summary = run(path, tmp_path)
    assert summary.counts["frames"] == 2
    assert summary.counts["frames_skipped"] == {
        "duplicate_stamp": 1,
        "no_valid_pixels": 1,
        "non_monotonic_stamp": 1,
    }
    assert [f["source_index"] for f in tables["frames"]] == [0, 4]
    assert any("skipped 1 depth frame(s): duplicate stamp" in w for w in summary.warnings)


def test_all_nan_frames_are_an_error_not_an_empty_result(tmp_path: Path) -> None:
    nan = np.full((3, 4), np.nan, np.float32)
    path = header_stamps(tmp_path / "s.mcap", [0.0, 0.1], [nan, nan])
    with pytest.raises(
        IngestError, match=r"none of the 2 messages on .* is a usable depth frame \(skipped: \{'nan': 2\}\)"
    ):
        run(path, tmp_path)


def test_missing_camera_info(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    with RecordingWriter(path, "mcap-ros2") as w:
        w.write_depth(DEPTH_TOPIC, FIRST_STAMP_NS, np.ones((3, 4), np.uint16), frame_id="cam")
    with pytest.raises(
        RecordingError, match=r"s.mcap: no sensor_msgs/CameraInfo topic; ingest needs the depth intrinsics"
    ):
        run(path, tmp_path)


def test_unknown_depth_encoding(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    with RecordingWriter(path, "mcap-ros2") as w:
        w.write_camera_info(INFO_TOPIC, FIRST_STAMP_NS, width=4, height=3, K=K, D=[0.0] * 5, frame_id="cam")
        t = w.typestore.types
        msg = t["sensor_msgs/msg/Image"](
            header=t["std_msgs/msg/Header"](
                stamp=t["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="cam"
            ),
            height=3,
            width=4,
            encoding="8UC1",
            is_bigendian=0,
            step=4,
            data=np.zeros(12, np.uint8),
        )
        w.write(DEPTH_TOPIC, "sensor_msgs/msg/Image", msg, FIRST_STAMP_NS)
    with pytest.raises(
        RecordingError, match=rf"{DEPTH_TOPIC} message 0: unknown depth encoding '8UC1'; expected one of"
    ):
        run(path, tmp_path)


def test_frame_size_must_match_camera_info(tmp_path: Path) -> None:
    path = header_stamps(tmp_path / "s.mcap", [0.0], [np.ones((5, 4), np.uint16)])
    with pytest.raises(IngestError, match=r"message 0: frame is 4x5 but .*camera_info says 4x3"):
        run(path, tmp_path)


def test_joint_names_that_do_not_match_the_robot(tmp_path: Path) -> None:
    truth = write_scan(tmp_path / "s.mcap", "mcap-ros2", joint_names=[f"axis{i}" for i in range(6)])
    with pytest.raises(
        RobotModelError, match=r"/joint_states: joint names \['axis0', .*\] do not match the robot model"
    ):
        run(truth.path, tmp_path)


def test_empty_recording(tmp_path: Path) -> None:
    path = tmp_path / "s.mcap"
    with RecordingWriter(path, "mcap-ros2") as w:
        w.write_camera_info(INFO_TOPIC, FIRST_STAMP_NS, width=4, height=3, K=K, D=[0.0] * 5, frame_id="cam")
    with pytest.raises(RecordingError, match=r"no depth image topic"):
        run(path, tmp_path)
    with pytest.raises(RecordingError, match=r"no topic /nope \(depth\) in this recording"):
        run(path, tmp_path, IngestSettings(topics=TopicOverrides(depth="/nope")))


@pytest.mark.parametrize(
    ("fmt", "name"), [("ros1", "s.bag"), ("mcap-ros2", "s.mcap"), ("ros2-mcap", "s_bag")]
)
def test_truncated_recordings(tmp_path: Path, fmt: str, name: str) -> None:
    truth = write_scan(tmp_path / name, fmt, n_frames=8)  # type: ignore[arg-type]
    files = [truth.path] if truth.path.is_file() else sorted(truth.path.glob("*.mcap"))
    data = files[0].read_bytes()
    files[0].write_bytes(data[: len(data) // 2])
    with pytest.raises(RecordingFormatError, match=r"truncated or corrupt|truncated"):
        run(truth.path, tmp_path)


def test_index_listing_more_messages_than_present(tmp_path: Path) -> None:
    truth = write_scan(tmp_path / "s_bag", "ros2-sqlite3", n_frames=5)
    meta = truth.path / "metadata.yaml"
    info = yaml.safe_load(meta.read_text())
    # Claim 7 depth messages where 5 are stored (a bag cut short after its metadata was written).
    for topic in info["rosbag2_bagfile_information"]["topics_with_message_count"]:
        if topic["topic_metadata"]["name"] == DEPTH_TOPIC:
            topic["message_count"] = 7
    meta.write_text(yaml.safe_dump(info))
    with pytest.raises(
        RecordingFormatError, match=rf"the index lists 7 messages on {DEPTH_TOPIC} but 5 could be read"
    ):
        run(truth.path, tmp_path)


def test_not_a_recording(tmp_path: Path) -> None:
    path = tmp_path / "notes.bag"
    path.write_text("hello")
    with pytest.raises(RecordingFormatError, match=r"notes.bag: not a recording \(starts with b'hello'\)"):
        run(path, tmp_path)


def test_joint_samples_logged_out_of_order_are_sorted_and_said() -> None:
    from types import SimpleNamespace

    from cellscan.recordings.models.robot import RobotModel
    from cellscan.stages.ingest.joints import JointSamples
    from cellscan.stages.ingest.stage import JOINT_SKIPS

    robot = RobotModel.builtin()
    samples = JointSamples()
    for stamp in (3, 1, 2, 2):
        msg = SimpleNamespace(name=robot.joint_names, position=[0.1 * stamp] * 6, header=None)
        samples.add(msg, stamp, "rec: /joint_states")
    stamps, rows = samples.table(robot, "rec: /joint_states")
    assert stamps.tolist() == [1, 2, 3] and rows[:, 0].tolist() == pytest.approx([0.1, 0.2, 0.3])
    assert samples.skipped == {"reordered": 1, "duplicate_stamp": 1}
    assert (
        JOINT_SKIPS["reordered"].format(n=1)
        == "1 joint sample(s) were logged out of stamp order; sorted by stamp"
    )
