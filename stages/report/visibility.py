"""Coverage of the reference: of the surface the recorded poses could see, and of the whole surface.

A full scan of a part on a table never sees its bottom face, and a scan from one side not its far
side; the share of the whole mesh reads as a bad scan when it is not. The visible surface is what at
least one recorded camera pose could see within the acceptable range, unoccluded by the part and its
support (ray casting, :func:`cellscan.recordings.geometry.scoring.observable`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
import pyarrow.parquet as pq
from scipy.spatial import cKDTree

from cellscan.recordings.geometry.scoring import observable
from cellscan.recordings.geometry.surface import Surface, sample_surface
from cellscan.recordings.models.camera import CameraIntrinsics
from cellscan.stages.report.background import SupportPlane
from cellscan.stages.report.errors import ReportError

COVERAGE_SAMPLES = 100_000
COVERED_WITHIN_M = 0.0015  # a surface sample is covered when a measured point lies this close


@dataclass(frozen=True)
class Coverage:
    """Coverage of the reference by the cloud.

    Attributes:
        samples: (M, 3) surface samples, base frame.
        covered: (M,) a measured point lies within :data:`COVERED_WITHIN_M`.
        visible: (M,) a recorded pose could see the sample; None without poses.
    """

    samples: np.ndarray
    covered: np.ndarray
    visible: np.ndarray | None

    @property
    def surface(self) -> float:
        """Share of the whole reference surface that is covered."""
        return float(self.covered.mean())

    @property
    def visible_share(self) -> float | None:
        """Share of the reference surface the poses could see."""
        return None if self.visible is None else float(self.visible.mean())

    @property
    def of_visible(self) -> float | None:
        """Share of the visible surface that is covered (None without poses or when nothing is visible)."""
        if self.visible is None or not self.visible.any():
            return None
        return float(self.covered[self.visible].mean())


@dataclass(frozen=True)
class Viewpoints:
    """The recorded camera poses and intrinsics, and the acceptable range of the merge."""

    poses: np.ndarray
    camera: CameraIntrinsics
    min_range_m: float
    max_range_m: float


def read_viewpoints(ingest_dir: Path, min_range_m: float, max_range_m: float) -> Viewpoints | None:
    """The camera poses (``poses.parquet``) and intrinsics (``camera.parquet``) of an ingest folder.

    Returns:
        None when ingest found no pose with a hand-eye (``base_T_camera`` null).

    Raises:
        ReportError: ``camera.parquet`` or ``poses.parquet`` is missing.
    """
    for name in ("camera.parquet", "poses.parquet"):
        if not (ingest_dir / name).is_file():
            raise ReportError(f"{ingest_dir / name}: missing; run `cellscan ingest` into this workspace")
    row = pq.read_table(ingest_dir / "camera.parquet").to_pylist()[0]
    keys = ("width", "height", "fx", "fy", "cx", "cy", "distortion_model", "frame_id")
    camera = CameraIntrinsics(**{k: row[k] for k in keys}, distortion=tuple(row["distortion"]))
    column = pq.read_table(ingest_dir / "poses.parquet", columns=["base_T_camera"]).column("base_T_camera")
    poses = [p for p in column.to_pylist() if p is not None]
    if not poses:
        return None
    return Viewpoints(np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4), camera, min_range_m, max_range_m)


def support_quad(plane: SupportPlane, centre: np.ndarray, half_size_m: float) -> o3d.geometry.TriangleMesh:
    """A square of the support plane around ``centre``'s projection: it hides what lies under it."""
    normal = plane.normal
    u = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    foot = centre - plane.signed_distance(centre[None])[0] * normal
    corners = [foot + half_size_m * (a * u + b * v) for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    return o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(corners)),
        o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 2, 3]], dtype=np.int32)),
    )


def coverage(
    part_points: np.ndarray,
    mesh: o3d.geometry.TriangleMesh | None,
    reference_points: np.ndarray,
    plane: SupportPlane | None,
    viewpoints: Viewpoints | None,
) -> Coverage:
    """Coverage of the reference by the part's points, overall and of what the poses could see.

    Args:
        part_points: The measured points of the part (background and no data removed), base frame.
        mesh: The reference mesh (base frame), or None for a reference cloud.
        reference_points: The reference cloud's points, used as the samples when there is no mesh.
        plane: The support plane: it occludes, like the part.
        viewpoints: The recorded poses; None gives no visible coverage.
    """
    if mesh is None:
        samples, normals = reference_points, None
    else:
        samples, normals = sample_surface(Surface(mesh), COVERAGE_SAMPLES, seed=0)
    covered = np.zeros(len(samples), dtype=bool)
    if len(part_points):
        distance, _ = cKDTree(part_points).query(samples, k=1, distance_upper_bound=COVERED_WITHIN_M)
        covered = distance <= COVERED_WITHIN_M
    visible = None
    if viewpoints is not None and mesh is not None and normals is not None:
        scene = o3d.geometry.TriangleMesh(mesh)
        if plane is not None:
            lo, hi = np.asarray(mesh.get_min_bound()), np.asarray(mesh.get_max_bound())
            scene += support_quad(plane, (lo + hi) / 2, 2.0 * float(np.linalg.norm(hi - lo)))
        visible = observable(
            Surface(scene),
            samples,
            normals,
            viewpoints.poses,
            viewpoints.camera,
            viewpoints.min_range_m,
            viewpoints.max_range_m,
        )
    return Coverage(samples, np.asarray(covered), visible)
