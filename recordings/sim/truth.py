"""Ground truth written beside every simulated recording.

``<recording>.truth/`` holds ``truth.json`` (hand-eye, part pose, scene, noise model, kinematic
errors, intrinsics, rates, seed), ``poses.parquet`` (per rendered frame: camera stamp, trajectory time,
true joint angles, true ``base_T_flange`` and ``base_T_camera``) and ``scene.ply`` (the scene meshes in
the robot base frame, metres). Written to a temporary folder and renamed, like every artefact.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import open3d as o3d
import pyarrow as pa
import pyarrow.parquet as pq

from cellscan.recordings.sim.cell import SimulatedCell

MATRIX = pa.list_(pa.float64(), 16)


def truth_dir(recording: Path) -> Path:
    """Where the ground truth of a recording lives."""
    return recording.with_name(recording.name + ".truth")


def write_truth(
    recording: Path, cell: SimulatedCell, scene: o3d.geometry.TriangleMesh, extra: dict[str, Any]
) -> Path:
    """Write the ground truth of a simulated capture beside ``recording``; return its folder."""
    final = truth_dir(recording)
    tmp = final.with_name(final.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    frames = cell.frames
    pq.write_table(
        pa.table(
            {
                "index": pa.array(np.arange(len(frames)), pa.int32()),
                "stamp_ns": pa.array([f.stamp_ns for f in frames], pa.int64()),
                "t_s": pa.array([f.t_s for f in frames], pa.float64()),
                "q_true": pa.array([f.q_true.tolist() for f in frames], pa.list_(pa.float64())),
                "base_T_flange": pa.array([f.base_T_flange.reshape(-1) for f in frames], MATRIX),
                "base_T_camera": pa.array([f.base_T_camera.reshape(-1) for f in frames], MATRIX),
            }
        ),
        tmp / "poses.parquet",
    )
    o3d.io.write_triangle_mesh(tmp / "scene.ply", scene, write_ascii=False)
    intr = cell.camera.intrinsics
    info = {
        "flange_T_camera": cell.flange_T_camera.reshape(-1).tolist(),
        "kinematic_errors": cell.errors.to_dict(),
        "noise": cell.camera.model.to_dict(),
        "intrinsics": {**asdict(intr), "distortion": list(intr.distortion)},
        "fps": cell.fps,
        "joint_rate_hz": cell.joint_rate_hz,
        "start_ns": cell.start_ns,
        "frames": len(frames),
        **extra,
    }
    (tmp / "truth.json").write_text(json.dumps(info, indent=2, sort_keys=True) + "\n")
    shutil.rmtree(final, ignore_errors=True)
    tmp.rename(final)
    return final


def read_truth_poses(recording: Path) -> tuple[np.ndarray, np.ndarray]:
    """(camera stamps, true base_T_camera (N, 4, 4)) from a recording's ground truth."""
    table = pq.read_table(truth_dir(recording) / "poses.parquet")
    stamps = table.column("stamp_ns").to_numpy()
    poses = np.array(table.column("base_T_camera").to_pylist()).reshape(-1, 4, 4)
    return stamps, poses
