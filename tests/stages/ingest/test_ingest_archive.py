"""Ingest, merge and inspect of an industrial_reconstruction archive folder."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from click.testing import CliRunner
from factory import write_ir_archive

from cellscan.pipeline.cli import cli
from cellscan.stages.ingest import read_depth


def test_ingest_and_merge_an_archive(tmp_path: Path) -> None:
    truth = write_ir_archive(tmp_path / "scan")
    ws = tmp_path / "ws"
    result = CliRunner().invoke(cli, ["ingest", str(truth.path), "-o", str(ws)])
    assert result.exit_code == 0, result.output
    ingest_dir = ws / "ingest"
    frames = pq.read_table(ingest_dir / "frames.parquet").to_pylist()
    assert [r["stamp_ns"] for r in frames] == [0, 33_333_333, 66_666_667, 100_000_000]
    for row, depth in zip(frames, truth.frames, strict=True):
        np.testing.assert_array_equal(read_depth(row), depth)
    camera = pq.read_table(ingest_dir / "camera.parquet").to_pylist()[0]
    assert (camera["width"], camera["height"], camera["fx"], camera["cx"], camera["cy"]) == (
        64,
        48,
        truth.K[0, 0],
        truth.K[0, 2],
        truth.K[1, 2],
    )
    assert (camera["depth_scale"], camera["depth_scale_source"]) == (0.001, "default for 16UC1")
    poses = pq.read_table(ingest_dir / "poses.parquet").to_pylist()
    assert [r["index"] for r in poses] == [0, 1, 2, 3]
    assert all(r["base_T_flange"] is None for r in poses)
    got = np.asarray([r["base_T_camera"] for r in poses]).reshape(-1, 4, 4)
    np.testing.assert_allclose(got, np.stack(truth.poses), atol=1e-7)
    manifest = json.loads((ingest_dir / "manifest.json").read_text())
    assert manifest["counts"]["format"] == "industrial_reconstruction archive"
    assert manifest["counts"]["pose_source"] == "/tf base_link -> camera_depth_optical_frame"
    assert any("keeps no stamps" in note for note in manifest["notes"])

    merged = CliRunner().invoke(cli, ["merge", "-o", str(ws)])
    assert merged.exit_code == 0, merged.output
    header = (ws / "merge" / "cloud.ply").read_bytes().split(b"end_header")[0].decode()
    vertices = int(next(line.split()[2] for line in header.splitlines() if line.startswith("element vertex")))
    assert vertices > 100


def test_inspect_an_archive(tmp_path: Path) -> None:
    truth = write_ir_archive(tmp_path / "scan", n_frames=2)
    result = CliRunner().invoke(cli, ["inspect", str(truth.path)])
    assert result.exit_code == 0, result.output
    assert "format:    industrial_reconstruction archive" in result.output
    assert "depth:             /camera/depth/image" in result.output
    assert "base_link -> camera_depth_optical_frame" in result.output
