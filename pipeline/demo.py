"""The built-in demo: simulate a scan, run every stage that exists, and check the result against truth.

Until the simulated cell and the merge and report stages land, the demo scans the table plane with the
analytic simulator of :mod:`cellscan.recordings.synthetic` and checks ingest's poses and back-projected
points against the simulator's truth.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from cellscan.pipeline.runner import StageRun, run_stage
from cellscan.recordings.camera import CameraIntrinsics
from cellscan.recordings.synthetic import PlaneScanSpec, PlaneScanTruth, write_plane_scan
from cellscan.stages.ingest import IngestSettings, read_depth


@dataclass(frozen=True)
class DemoResult:
    """What the demo did and how close it came to the truth."""

    recording: Path
    ingest: StageRun
    pose_error_m: float
    plane_mean_mm: float
    plane_rms_mm: float
    points: int


def run_demo(ws: Path, spec: PlaneScanSpec) -> DemoResult:
    """Simulate a scan into ``WS/recording``, ingest it, and compare with the simulator's truth."""
    recording = ws / "recording" / "demo_scan"
    recording.parent.mkdir(parents=True, exist_ok=True)
    truth = write_plane_scan(recording, spec)
    run = run_stage(ws, "ingest", IngestSettings(), {"recording": recording})
    pose_error, residuals = compare(ws / "ingest", truth)
    return DemoResult(
        recording=recording,
        ingest=run,
        pose_error_m=pose_error,
        plane_mean_mm=float(residuals.mean() * 1e3),
        plane_rms_mm=float(np.sqrt(np.mean(residuals**2)) * 1e3),
        points=len(residuals),
    )


def compare(ingest_dir: Path, truth: PlaneScanTruth) -> tuple[float, np.ndarray]:
    """Largest pose error against truth (m) and every point's height above the true table (m)."""
    camera_row = pq.read_table(ingest_dir / "camera.parquet").to_pylist()[0]
    camera = CameraIntrinsics(
        **{
            k: camera_row[k]
            for k in ("width", "height", "fx", "fy", "cx", "cy", "distortion_model", "frame_id")
        },
        distortion=tuple(camera_row["distortion"]),
    )
    poses = pq.read_table(ingest_dir / "poses.parquet").to_pylist()
    frames = pq.ParquetFile(ingest_dir / "frames.parquet")
    by_index = {p["index"]: np.asarray(p["base_T_camera"]).reshape(4, 4) for p in poses}
    pose_error, residuals = 0.0, []
    for batch in frames.iter_batches(batch_size=16):
        for row in batch.to_pylist():
            base_T_camera = by_index[row["index"]]
            pose_error = max(
                pose_error, float(np.abs(base_T_camera - truth.base_T_camera[row["index"]]).max())
            )
            points = camera.backproject(read_depth(row) * camera_row["depth_scale"])
            residuals.append(points @ base_T_camera[2, :3] + base_T_camera[2, 3] - truth.table_z_m)
    return pose_error, np.concatenate(residuals)
