"""Ingest of recordings posed by their transform tree (/tf and /tf_static) instead of joint states."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner
from factory import (
    DEPTH_TOPIC,
    FIRST_STAMP_NS,
    FLANGE_FRAME,
    INFO_TOPIC,
    OPTICAL_FRAME,
    camera_chain,
    compose,
    depth_frame,
    write_scan,
)
from scipy.spatial.transform import Rotation

from cellscan.pipeline.cli import cli
from cellscan.recordings.formats.writer import Format, RecordingWriter
from cellscan.stages.ingest import IngestSettings, IngestSummary, ingest
from cellscan.stages.ingest.errors import IngestError

FPS = 30.0
TF_RATE_HZ = 50.0
N_FRAMES = 4
K = np.array([[22.4, 0.0, 15.5], [0.0, 22.4, 11.5], [0.0, 0.0, 1.0]])


def tool_pose(t_s: float) -> np.ndarray:
    """base_link_T_tool0: constant linear and angular velocity, so slerp and lerp are exact."""
    out = np.eye(4)
    out[:3, :3] = (
        Rotation.from_rotvec([0.1, -0.2, 0.9]).as_matrix()
        @ Rotation.from_rotvec([0.0, 0.0, 0.8 * t_s]).as_matrix()
    )
    out[:3, 3] = [1.0 + 0.3 * t_s, -0.2 + 0.1 * t_s, 1.2 - 0.05 * t_s]
    return out


def frame_stamps() -> list[int]:
    # Off the /tf sample grid so every frame is interpolated.
    return [FIRST_STAMP_NS + 7_000_000 + round(i * 1e9 / FPS) for i in range(N_FRAMES)]


def write_tf_scan(
    path: Path,
    fmt: Format,
    *,
    tf_start_ns: int = FIRST_STAMP_NS,
    direct: bool = False,
) -> list[int]:
    """Depth frames posed by dynamic ``base_link -> tool0`` on /tf and the static camera chain.

    With ``direct`` /tf holds ``base_link -> camera_depth_optical_frame`` and there is no /tf_static.

    Returns:
        The frame stamps.
    """
    rng = np.random.default_rng(0)
    stamps = frame_stamps()
    end = stamps[-1] + 50_000_000
    tf_stamps = list(range(tf_start_ns, end, round(1e9 / TF_RATE_HZ)))
    hand_eye = compose(camera_chain())
    with RecordingWriter(path, fmt) as writer:
        if not direct:
            writer.write_tf(FIRST_STAMP_NS, camera_chain(), static=True)
        events = sorted([(s, "tf") for s in tf_stamps] + [(s, "frame") for s in stamps])
        for stamp, kind in events:
            t_s = (stamp - FIRST_STAMP_NS) / 1e9
            if kind == "tf":
                child, pose = (
                    (OPTICAL_FRAME, tool_pose(t_s) @ hand_eye) if direct else (FLANGE_FRAME, tool_pose(t_s))
                )
                writer.write_tf(stamp, [("base_link", child, pose)], static=False)
            else:
                writer.write_camera_info(
                    INFO_TOPIC, stamp, width=32, height=24, K=K, D=(0.0,) * 5, frame_id=OPTICAL_FRAME
                )
                writer.write_depth(
                    DEPTH_TOPIC,
                    stamp,
                    depth_frame(rng, 32, 24, "16UC1"),
                    frame_id=OPTICAL_FRAME,
                    encoding="16UC1",
                )
    return stamps


def run(
    path: Path, tmp_path: Path, settings: IngestSettings | None = None
) -> tuple[list[dict[str, Any]], IngestSummary]:
    out = tmp_path / "out"
    out.mkdir()
    summary = ingest(path, settings or IngestSettings(), out)
    return pq.read_table(out / "poses.parquet").to_pylist(), summary


def matrices(rows: list[dict[str, Any]], column: str) -> np.ndarray:
    return np.asarray([r[column] for r in rows]).reshape(-1, 4, 4)


@pytest.mark.parametrize(
    ("fmt", "name"),
    [
        ("ros1", "scan.bag"),
        ("ros2-mcap", "scan_bag"),
        ("ros2-sqlite3", "scan_bag"),
        ("mcap-ros2", "scan.mcap"),
    ],
)
def test_poses_from_dynamic_tool0_and_static_hand_eye(tmp_path: Path, fmt: Format, name: str) -> None:
    stamps = write_tf_scan(tmp_path / name, fmt)
    rows, summary = run(tmp_path / name, tmp_path)
    hand_eye = compose(camera_chain())
    truth = np.stack([tool_pose((s - FIRST_STAMP_NS) / 1e9) for s in stamps])
    assert [r["stamp_ns"] for r in rows] == stamps
    assert np.allclose(matrices(rows, "base_T_flange"), truth, atol=1e-9)
    assert np.allclose(matrices(rows, "base_T_camera"), truth @ hand_eye, atol=1e-9)
    assert summary.counts["pose_source"] == (
        f"/tf base_link -> tool0 -> camera_link -> camera_depth_frame -> {OPTICAL_FRAME}"
    )
    assert summary.counts["hand_eye_source"] == f"/tf_static tool0 -> {OPTICAL_FRAME}"
    assert summary.counts["poses"] == N_FRAMES and summary.counts["frames_outside_tf_data"] == 0
    assert summary.counts["joint_samples"] == 0
    assert summary.warnings == []


def test_chain_straight_to_the_optical_frame_has_no_flange_pose(tmp_path: Path) -> None:
    stamps = write_tf_scan(tmp_path / "scan.bag", "ros1", direct=True)
    rows, summary = run(tmp_path / "scan.bag", tmp_path)
    truth = np.stack([tool_pose((s - FIRST_STAMP_NS) / 1e9) for s in stamps]) @ compose(camera_chain())
    assert np.allclose(matrices(rows, "base_T_camera"), truth, atol=1e-9)
    assert all(r["base_T_flange"] is None for r in rows)
    assert summary.counts["pose_source"] == f"/tf base_link -> {OPTICAL_FRAME}"


def test_frames_before_the_tf_data_are_counted_and_named(tmp_path: Path) -> None:
    # /tf starts after the second frame: those two frames cannot be reached, never extrapolated.
    stamps = write_tf_scan(tmp_path / "scan.mcap", "mcap-ros2", tf_start_ns=frame_stamps()[1] + 1)
    rows, summary = run(tmp_path / "scan.mcap", tmp_path)
    assert [r["index"] for r in rows] == [2, 3] and [r["stamp_ns"] for r in rows] == stamps[2:]
    assert summary.counts["frames_outside_tf_data"] == 2
    assert summary.counts["frames_outside_tf_edges"] == {"base_link -> tool0": 2}
    assert summary.warnings == [
        "2 of 4 frames lie outside the /tf data at their stamps and have no pose (not extrapolated): "
        "base_link -> tool0 (2 frames; samples 1700000000.040 .. 1700000000.140 s)"
    ]


def test_poses_option_picks_the_source(tmp_path: Path) -> None:
    write_tf_scan(tmp_path / "tf.bag", "ros1")
    rows, summary = run(tmp_path / "tf.bag", tmp_path, IngestSettings(poses="joints"))
    assert rows == [] and "pose_source" not in summary.counts
    # A joint-state recording's /tf_static holds only the hand-eye: no chain from the base.
    truth = write_scan(tmp_path / "scan.bag", "ros1")
    with pytest.raises(IngestError, match=r"scan.bag: /tf: frame base_link is not in the transform tree"):
        ingest(truth.path, IngestSettings(poses="tf"), tmp_path / "out")


def test_unknown_camera_frame_names_the_frames_and_the_option(tmp_path: Path) -> None:
    write_tf_scan(tmp_path / "scan.bag", "ros1")
    settings = IngestSettings(camera_frame="camera_color_optical_frame")
    with pytest.raises(IngestError) as err:
        run(tmp_path / "scan.bag", tmp_path, settings)
    assert str(err.value) == (
        f"{tmp_path / 'scan.bag'}: /tf: frame camera_color_optical_frame is not in the transform tree "
        "(frames: base_link, camera_depth_frame, camera_depth_optical_frame, camera_link, tool0); name the "
        "chain's end with --camera-frame"
    )


def test_parameters_hold_the_pose_options_only_when_given() -> None:
    assert "poses" not in IngestSettings().to_params()
    assert IngestSettings(poses="tf", camera_frame="cam").to_params()["poses"] == "tf"


def test_cli_poses_tf_and_camera_frame(tmp_path: Path) -> None:
    write_tf_scan(tmp_path / "scan.bag", "ros1")
    args = ["ingest", str(tmp_path / "scan.bag"), "-o", str(tmp_path / "ws"), "--poses", "tf"]
    result = CliRunner().invoke(cli, [*args, "--camera-frame", "camera_link"])
    assert result.exit_code == 0, result.output
    rows = pq.read_table(tmp_path / "ws" / "ingest" / "poses.parquet").to_pylist()
    assert len(rows) == N_FRAMES


def test_inspect_shows_the_tree(tmp_path: Path) -> None:
    write_tf_scan(tmp_path / "scan.bag", "ros1")
    result = CliRunner().invoke(cli, ["inspect", str(tmp_path / "scan.bag")])
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    start = lines.index("transforms: 4")
    assert lines[start + 1 : start + 5] == [
        "  base_link -> tool0                                dynamic  8 samples, "
        "2023-11-14T22:13:20.000+00:00 .. 2023-11-14T22:13:20.140+00:00",
        "  tool0 -> camera_link                              static",
        "  camera_link -> camera_depth_frame                 static",
        "  camera_depth_frame -> camera_depth_optical_frame  static",
    ]
    assert "  poses:             /tf" in lines
