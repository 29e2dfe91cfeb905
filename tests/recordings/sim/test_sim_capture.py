"""The simulated cell through ``cellscan capture``: ingest gives back its truth, replay its frames."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from cellscan.pipeline.cli import cli
from cellscan.recordings.drivers.replay import ReplayCamera, ReplayClock
from cellscan.recordings.sim.choices import SCENES
from cellscan.recordings.sim.depth_camera import DepthNoiseModel, SimulatedDepthCamera
from cellscan.recordings.sim.scan import SimScanSpec, d415_intrinsics, scene_mesh, simulate_capture
from cellscan.recordings.sim.truth import read_truth_poses, truth_dir
from cellscan.stages.ingest import IngestSettings, ingest, read_depth

SMALL = ["--resolution", "96x54", "--max-frames", "8"]


def sim(tmp_path: Path, name: str, *args: str) -> Path:
    out = tmp_path / name
    result = CliRunner().invoke(
        cli, ["capture", "-o", str(out), "--camera", "sim", "--robot", "sim", *SMALL, *args]
    )
    assert result.exit_code == 0, result.output
    assert "capture: 8 frames" in result.output and "0 dropped" in result.output
    return out


def ingested(
    recording: Path, tmp_path: Path, settings: IngestSettings | None = None
) -> tuple[list[dict[str, Any]], np.ndarray]:
    out = tmp_path / f"ws-{recording.name}-{id(settings)}"
    out.mkdir()
    ingest(recording, settings or IngestSettings(), out)
    frames = pq.read_table(out / "frames.parquet").to_pylist()
    poses = np.array(pq.read_table(out / "poses.parquet").column("base_T_camera").to_pylist()).reshape(
        -1, 4, 4
    )
    return frames, poses


@pytest.mark.parametrize("fmt", ["ros2-mcap", "ros1", "mcap-ros2"])
def test_ingest_gives_back_the_true_poses_and_frames(tmp_path: Path, fmt: str) -> None:
    recording = sim(tmp_path, "scan.bag" if fmt == "ros1" else "scan", "--format", fmt, "--seed", "3")
    frames, poses = ingested(recording, tmp_path)
    stamps, truth = read_truth_poses(recording)
    assert [f["stamp_ns"] for f in frames] == stamps.tolist()
    assert np.abs(poses - truth).max() < 1e-9
    # The frames are bit-exact: a fresh simulated camera with the same seed renders the same counts.
    info = json.loads((truth_dir(recording) / "truth.json").read_text())
    spec = SimScanSpec(width=96, height=54)
    camera = SimulatedDepthCamera(
        [scene_mesh(spec)], d415_intrinsics(96, 54), DepthNoiseModel(**info["noise"]), seed=3
    )
    for row, pose in zip(frames, truth, strict=True):
        np.testing.assert_array_equal(read_depth(row), camera.capture(pose))


def test_replay_of_a_simulated_recording_yields_its_frames_and_stamps(tmp_path: Path) -> None:
    recording = sim(tmp_path, "scan")
    frames, _ = ingested(recording, tmp_path)
    with ReplayCamera(recording, ReplayClock("fast")) as camera:
        replayed = list(camera.frames())  # type: ignore[attr-defined]
    assert [f.stamp_ns for f in replayed] == [f["stamp_ns"] for f in frames]
    for frame, row in zip(replayed, frames, strict=True):
        np.testing.assert_array_equal(frame.depth, read_depth(row))


def test_time_offset_is_simulated_and_undone_by_ingest(tmp_path: Path) -> None:
    recording = sim(tmp_path, "scan", "--time-offset", "0.05")
    _, truth = read_truth_poses(recording)
    naive_frames, naive = ingested(recording, tmp_path)
    _, corrected = ingested(recording, tmp_path, IngestSettings(time_offset_s=0.05))
    # Uncorrected, the first two frames' camera stamps (-50 ms, -17 ms) precede the joint data (no pose:
    # never extrapolated) and the rest are posed 50 ms early.
    assert len(naive_frames) == 8 and len(naive) == 6
    assert np.abs(naive - truth[2:]).max() > 1e-5
    assert np.abs(corrected - truth).max() < 1e-9


def test_kinematic_errors_make_the_world_differ_from_the_model(tmp_path: Path) -> None:
    recording = sim(
        tmp_path, "scan", "--joint-offsets", "0,0.001,0,0,0,0", "--link-errors", "0,0,0.002,0,0,0"
    )
    _, truth = read_truth_poses(recording)
    _, nominal = ingested(recording, tmp_path)
    error = np.linalg.norm(nominal[:, :3, 3] - truth[:, :3, 3], axis=1)
    # 1 mrad at joint 2 over a ~1 m lever plus 2 mm of link length: millimetres, not zero, not metres.
    assert np.all((error > 5e-4) & (error < 5e-3))
    info = json.loads((truth_dir(recording) / "truth.json").read_text())
    assert info["kinematic_errors"]["joint_offsets_rad"][1] == 0.001


def test_truth_is_complete(tmp_path: Path) -> None:
    recording = sim(tmp_path, "scan", "--noise", "paper")
    folder = truth_dir(recording)
    assert sorted(p.name for p in folder.iterdir()) == ["poses.parquet", "scene.ply", "truth.json"]
    info = json.loads((folder / "truth.json").read_text())
    assert info["noise"]["noise"] == "fixed" and info["noise"]["sigma_m"] == 0.005
    assert len(info["flange_T_camera"]) == 16 and info["frames"] == 8 and info["scene"] == "part_a"


def test_calibration_scene_and_realtime_pace(tmp_path: Path) -> None:
    recording = sim(tmp_path, "calib", "--scene", "table", "--kind", "calibration", "--pace", "realtime")
    frames, poses = ingested(recording, tmp_path)
    assert len(frames) == 8
    # /tf_static holds the nominal hand-eye, the truth one 10 mm and 3 degrees from it; the reported
    # joints carry the robot's repeatability noise, so the poses agree to a fraction of a millimetre.
    info = json.loads((truth_dir(recording) / "truth.json").read_text())
    nominal = np.array(info["nominal_flange_T_camera"]).reshape(4, 4)
    true_x = np.array(info["flange_T_camera"]).reshape(4, 4)
    error = np.linalg.inv(nominal) @ true_x
    assert np.linalg.norm(error[:3, 3]) == pytest.approx(0.010)
    assert np.degrees(np.arccos((np.trace(error[:3, :3]) - 1) / 2)) == pytest.approx(3.0)
    truth = read_truth_poses(recording)[1]
    recovered = poses @ np.linalg.inv(nominal) @ true_x
    assert np.abs(recovered[:, :3, 3] - truth[:, :3, 3]).max() < 5e-4
    assert info["joint_noise_rad"] == 5e-5 and info["noise"]["depth_scale_bias"] == 0.003


@pytest.mark.parametrize("name", SCENES)
def test_every_scene_captures_its_own_mesh(tmp_path: Path, name: str) -> None:
    # Each scene the capture command offers records that scene: the part's mesh placed on the table
    # in the truth, and frames whose depth sees it.
    out = tmp_path / name
    args = ["capture", "-o", str(out), "--scene", name, "--resolution", "96x54", "--max-frames", "2"]
    if name == "table":
        args += ["--kind", "calibration"]  # a scan path follows a part; the bare table is for calibration
    result = CliRunner().invoke(cli, args)
    assert result.exit_code == 0, result.output
    info = json.loads((truth_dir(out) / "truth.json").read_text())
    assert info["scene"] == name
    truth = o3d.io.read_triangle_mesh(truth_dir(out) / "scene.ply")
    expected = scene_mesh(SimScanSpec(scene=name, base_T_part=np.array(info["base_T_part"]).reshape(4, 4)))
    assert len(truth.triangles) == len(expected.triangles)
    np.testing.assert_allclose(np.asarray(truth.vertices), np.asarray(expected.vertices), atol=1e-6)
    frames, _ = ingested(out, tmp_path)
    assert len(frames) == 2 and all(f["valid_pixels"] > 0 for f in frames)


def test_mismatched_drivers_are_a_clear_error(tmp_path: Path) -> None:
    result = CliRunner().invoke(
        cli, ["capture", "-o", str(tmp_path / "x"), "--camera", "sim", "--robot", "replay"]
    )
    assert result.exit_code == 1
    assert result.output == (
        "Error: --camera sim with --robot replay: expected sim with sim, replay with replay, or realsense with abb\n"
    )
    assert not (tmp_path / "x").exists()


def test_capture_refuses_to_overwrite(tmp_path: Path) -> None:
    (tmp_path / "scan").mkdir()
    result = CliRunner().invoke(cli, ["capture", "-o", str(tmp_path / "scan"), *SMALL])
    assert result.exit_code == 1 and "already exists; refusing to overwrite" in result.output


def test_simulated_capture_library_call(tmp_path: Path) -> None:
    stats, truth = simulate_capture(
        tmp_path / "s", SimScanSpec(width=64, height=36, scene="part_d"), max_frames=3
    )
    assert stats.frames_written == 3 and truth.is_dir()
