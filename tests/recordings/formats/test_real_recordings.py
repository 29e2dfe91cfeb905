"""Every recording in ../shared/data/real must be read as it is."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from cellscan.recordings.formats.reader import open_recording
from cellscan.recordings.formats.tf import TransformTree
from cellscan.recordings.formats.topics import TF_TYPES
from cellscan.stages.ingest import IngestSettings, ingest, read_depth

LIBREALSENSE = [
    "librealsense_single_depth_color_640x480.bag",
    "derived_librealsense_rosbag2_mcap",
    "derived_librealsense_rosbag2_sqlite3",
]
ROSBAGJS = ["rosbagjs_example.bag", "rosbagjs_example-lz4.bag", "rosbagjs_example-bz2.bag"]
TALKER = ["rosbag2_talker_mcap", "rosbag2_talker_sqlite3"]


def test_every_real_recording_is_covered(real_data: Path) -> None:
    names = {p.name for p in real_data.iterdir() if p.name != "README.md"}
    assert names == set(LIBREALSENSE + ROSBAGJS + TALKER)


@pytest.mark.parametrize("name", LIBREALSENSE)
def test_librealsense_bag_ingests_in_all_forms(real_data: Path, tmp_path: Path, name: str) -> None:
    summary = ingest(real_data / name, IngestSettings(), tmp_path)
    assert summary.counts["frames"] == 2
    assert summary.counts["depth_scale"] == pytest.approx(0.001)
    assert summary.counts["depth_scale_source"].endswith("/option/Depth Units/value")
    camera = pq.read_table(tmp_path / "camera.parquet").to_pylist()[0]
    assert (camera["width"], camera["height"]) == (640, 480)
    assert camera["fx"] == pytest.approx(390.43, abs=0.01)
    assert camera["fy"] == pytest.approx(390.4315, abs=1e-4)
    assert camera["cx"] == pytest.approx(331.3879, abs=1e-4)
    assert camera["cy"] == pytest.approx(242.1873, abs=1e-4)
    assert camera["colmap_model"] == "PINHOLE"
    frames = pq.read_table(tmp_path / "frames.parquet").to_pylist()
    assert [f["encoding"] for f in frames] == ["mono16", "mono16"]
    depth = read_depth(frames[0])
    assert depth.shape == (480, 640) and depth.dtype == np.uint16
    assert 0 < frames[0]["valid_pixels"] < 640 * 480
    assert pq.read_table(tmp_path / "poses.parquet").num_rows == 0
    assert any("no joint states" in w for w in summary.warnings)


def test_librealsense_frames_identical_across_forms(real_data: Path, tmp_path: Path) -> None:
    digests = []
    for name in LIBREALSENSE:
        out = tmp_path / name
        out.mkdir()
        ingest(real_data / name, IngestSettings(), out)
        table = pq.read_table(out / "frames.parquet", columns=["stamp_ns", "depth"])
        digests.append(table.to_pylist())
    assert digests[0] == digests[1] == digests[2]


@pytest.mark.parametrize("name", ROSBAGJS)
def test_rosbagjs_tf_in_every_compression(real_data: Path, name: str) -> None:
    tree = TransformTree()
    with open_recording(real_data / name) as rec:
        assert rec.format == "ROS 1 bag"
        assert rec.topics["/tf"].msgtype in TF_TYPES
        for message in rec.messages(["/tf"]):
            tree.add_message(message.msg)
        assert rec.count(["/tf"]) == {"/tf": 2688}
        assert sum(rec.count(rec.topics).values()) == 8647
    assert tree.frames == {"world", "turtle1", "turtle2"}
    turtle1_T_turtle2 = tree.lookup("turtle1", "turtle2")
    world_T = {f: tree.lookup("world", f) for f in ("turtle1", "turtle2")}
    np.testing.assert_allclose(world_T["turtle1"] @ turtle1_T_turtle2, world_T["turtle2"], atol=1e-12)


@pytest.mark.parametrize("name", TALKER)
def test_talker_bag_is_read_despite_qos_mismatch(real_data: Path, name: str) -> None:
    with open_recording(real_data / name) as rec:
        counts = rec.count(rec.topics)
        assert counts == {"/topic": 10, "/rosout": 10, "/parameter_events": 0}
        assert any("QoS" in note for note in rec.notes)
        texts = [m.msg.data for m in rec.messages(["/topic"])]
    assert texts[0] == "Hello, world! 0" and len(texts) == 10


@pytest.mark.parametrize("name", TALKER)
def test_talker_bag_has_nothing_to_ingest(real_data: Path, tmp_path: Path, name: str) -> None:
    with pytest.raises(Exception, match=r"no depth image topic .* image topics: none"):
        ingest(real_data / name, IngestSettings(), tmp_path)
