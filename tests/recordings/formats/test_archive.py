"""industrial_reconstruction archives read as a recording: depth, camera_info and /tf messages."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from factory import write_ir_archive

from cellscan.recordings.formats.archive import CAMERA_FRAME, DEPTH_TOPIC, INFO_TOPIC, TF_TOPIC
from cellscan.recordings.formats.depth import decode_depth
from cellscan.recordings.formats.errors import ArchiveFormatError
from cellscan.recordings.formats.reader import open_recording
from cellscan.recordings.formats.tf import transform_to_matrix
from cellscan.recordings.models.camera import CameraIntrinsics


def test_archive_messages_are_what_was_written(tmp_path: Path) -> None:
    truth = write_ir_archive(tmp_path / "scan", n_frames=3)
    with open_recording(truth.path) as rec:
        assert rec.format == "industrial_reconstruction archive"
        assert {t: i.count for t, i in rec.topics.items()} == {DEPTH_TOPIC: 3, INFO_TOPIC: 1, TF_TOPIC: 3}
        assert (rec.start_ns, rec.end_ns) == (0, 66_666_667)
        assert rec.notes == [
            "the archive keeps no stamps: frame N (its file number) is stamped N / 30 s; poses are /tf "
            "base_link -> camera_depth_optical_frame (the archive's relative and tracking frames)"
        ]
        messages = list(rec.messages([DEPTH_TOPIC, INFO_TOPIC, TF_TOPIC]))
    infos = [m for m in messages if m.topic == INFO_TOPIC]
    camera = CameraIntrinsics.from_camera_info(infos[0].msg, "info")
    assert (camera.width, camera.height, camera.frame_id) == (64, 48, CAMERA_FRAME)
    assert (camera.fx, camera.fy, camera.cx, camera.cy) == (
        truth.K[0, 0],
        truth.K[1, 1],
        truth.K[0, 2],
        truth.K[1, 2],
    )
    assert camera.colmap_model()[0] == "PINHOLE"
    depths = [m for m in messages if m.topic == DEPTH_TOPIC]
    assert [m.log_time_ns for m in depths] == [0, 33_333_333, 66_666_667]
    for message, frame in zip(depths, truth.frames, strict=True):
        depth, encoding = decode_depth(message.msg, "sensor_msgs/msg/Image", "depth")
        assert encoding == "16UC1"
        np.testing.assert_array_equal(depth, frame)
    tfs = [m.msg.transforms[0] for m in messages if m.topic == TF_TOPIC]
    assert {(t.header.frame_id, t.child_frame_id) for t in tfs} == {("base_link", CAMERA_FRAME)}
    for stamped, pose in zip(tfs, truth.poses, strict=True):
        np.testing.assert_allclose(transform_to_matrix(stamped.transform), pose, atol=1e-7)


def test_frames_follow_the_file_numbers(tmp_path: Path) -> None:
    truth = write_ir_archive(tmp_path / "scan", n_frames=3)
    for sub, suffix in (("depth", "png"), ("pose", "pose")):
        (truth.path / sub / f"000001.{suffix}").rename(truth.path / sub / f"000010.{suffix}")
    with open_recording(truth.path) as rec:
        stamps = [m.log_time_ns for m in rec.messages([DEPTH_TOPIC])]
    assert stamps == [0, 66_666_667, 333_333_333]


def test_a_depth_image_without_its_pose_is_an_error(tmp_path: Path) -> None:
    truth = write_ir_archive(tmp_path / "scan", n_frames=3)
    (truth.path / "pose" / "000002.pose").unlink()
    with pytest.raises(ArchiveFormatError) as err:
        open_recording(truth.path)
    assert str(err.value) == (
        f"{truth.path / 'pose'}: no 000002.pose for depth/000002.png; expected one pose per depth image"
    )


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (
            "{",
            "cannot read (Expecting property name enclosed in double quotes: line 1 column 2 (char 1)); "
            "expected JSON with width, height and intrinsic_matrix (9 numbers, column-major)",
        ),
        (
            '{"width": 0, "height": 48, "intrinsic_matrix": []}',
            "width 0, height 48; expected positive integers",
        ),
        (
            '{"width": 64, "height": 48, "intrinsic_matrix": [1, 0, 0, 0, 1, 0, 0, 0]}',
            "intrinsic_matrix [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]; expected 9 finite numbers "
            "(column-major)",
        ),
    ],
)
def test_a_bad_intrinsic_file_is_an_error(tmp_path: Path, text: str, expected: str) -> None:
    truth = write_ir_archive(tmp_path / "scan", n_frames=1)
    (truth.path / "camera_intrinsic.json").write_text(text)
    with pytest.raises(ArchiveFormatError) as err:
        open_recording(truth.path)
    assert str(err.value) == f"{truth.path / 'camera_intrinsic.json'}: {expected}"


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (
            "1 0 0 0\n0 1 0 0\n0 0 1 0\n",
            "holds 12 numbers; expected a 4x4 matrix as 4 lines of 4 finite numbers",
        ),
        (
            "2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n",
            "not a rigid transform; expected a rotation and last row 0 0 0 1",
        ),
    ],
)
def test_a_bad_pose_file_is_an_error(tmp_path: Path, text: str, expected: str) -> None:
    truth = write_ir_archive(tmp_path / "scan", n_frames=2)
    (truth.path / "pose" / "000001.pose").write_text(text)
    with open_recording(truth.path) as rec, pytest.raises(ArchiveFormatError) as err:
        list(rec.messages([TF_TOPIC]))
    assert str(err.value) == f"{truth.path / 'pose' / '000001.pose'}: {expected}"


def test_an_8_bit_depth_png_is_an_error(tmp_path: Path) -> None:
    from PIL import Image

    truth = write_ir_archive(tmp_path / "scan", n_frames=1)
    png = truth.path / "depth" / "000000.png"
    Image.fromarray(np.zeros((48, 64), dtype=np.uint8)).save(png)
    with open_recording(truth.path) as rec, pytest.raises(ArchiveFormatError) as err:
        list(rec.messages([DEPTH_TOPIC]))
    assert str(err.value) == f"{png}: L image; expected a 16-bit grayscale PNG (depth counts)"
