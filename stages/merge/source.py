"""Posed depth frames for merging: from ingest artefacts (offline) or from drivers (streaming).

Either way a merge sees an iterator of :class:`PosedFrame` and the camera intrinsics; it never needs
the whole recording in memory.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from cellscan.recordings.models.camera import CameraIntrinsics
from cellscan.stages.ingest import read_depth
from cellscan.stages.merge.errors import MergeError


@dataclass(frozen=True)
class PosedFrame:
    """One depth frame with its pose.

    Attributes:
        index: Frame index (ingest's).
        stamp_ns: Camera stamp, ns.
        depth: (height, width) depth as recorded: uint16 counts or float32 metres; 0 or NaN = no data.
        scale: Metres per unit of ``depth`` (1.0 for float metres).
        base_T_camera: Camera pose in the robot base frame.
    """

    index: int
    stamp_ns: int
    depth: np.ndarray
    scale: float
    base_T_camera: np.ndarray

    @property
    def depth_m(self) -> np.ndarray:
        """Depth in metres, float32."""
        return self.depth.astype(np.float32) * np.float32(self.scale)


def read_camera(ingest_dir: Path) -> tuple[CameraIntrinsics, float]:
    """Intrinsics and depth scale from ``camera.parquet``."""
    path = ingest_dir / "camera.parquet"
    if not path.is_file():
        raise MergeError(f"{path}: missing; run `cellscan ingest` into this workspace first")
    row = pq.read_table(path).to_pylist()[0]
    keys = ("width", "height", "fx", "fy", "cx", "cy", "distortion_model", "frame_id")
    camera = CameraIntrinsics(**{k: row[k] for k in keys}, distortion=tuple(row["distortion"]))
    return camera, float(row["depth_scale"])


def read_poses(ingest_dir: Path) -> dict[int, np.ndarray]:
    """``base_T_camera`` by frame index from ``poses.parquet``.

    Raises:
        MergeError: No pose has a camera transform (no joint states or no hand-eye).
    """
    table = pq.read_table(ingest_dir / "poses.parquet", columns=["index", "base_T_camera"])
    poses = {
        int(i): np.asarray(m, dtype=np.float64).reshape(4, 4)
        for i, m in zip(
            table.column("index").to_pylist(), table.column("base_T_camera").to_pylist(), strict=True
        )
        if m is not None
    }
    if not poses:
        raise MergeError(
            f"{ingest_dir / 'poses.parquet'}: no frame has a base_T_camera (the recording had no joint "
            "states, or no hand-eye was known); give --flange-T-camera to ingest"
        )
    return poses


def ingest_frames(ingest_dir: Path, batch: int = 1) -> Iterator[PosedFrame]:
    """Stream the posed frames of an ingest folder, ``batch`` frames decoded at a time.

    One by default: a 16-frame batch (29 MB at 1280x720) is one allocation that Arrow's allocator
    gives back to the system when it is freed, and the next is faulted in anew, page by page; a
    frame's buffer is reused, so reading one at a time spends far less system time.
    """
    _, scale = read_camera(ingest_dir)
    poses = read_poses(ingest_dir)
    frames = pq.ParquetFile(ingest_dir / "frames.parquet")
    # One thread: the merge's own threads have the cores; Arrow's pool only contends with them.
    for record_batch in frames.iter_batches(batch_size=batch, use_threads=False):
        depth = record_batch.column("depth")
        # The depth as views of the batch's buffer, not bytes copied out of it (to_pylist): one copy
        # of each frame less; a frame's array keeps its batch alive.
        for i, row in enumerate(record_batch.drop_columns(["depth"]).to_pylist()):
            pose = poses.get(int(row["index"]))
            if pose is None:
                continue
            row["depth"] = depth[i].as_buffer()
            yield PosedFrame(int(row["index"]), int(row["stamp_ns"]), read_depth(row), scale, pose)
