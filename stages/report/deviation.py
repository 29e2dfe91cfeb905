"""Deviation of measured points from a reference, and the statistics of an inspection report.

Point-to-triangle for meshes; for reference clouds a local least-squares plane (plain nearest
neighbour would overstate the error by the point spacing); optional best-fit (ICP) alignment.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from cellscan.recordings.geometry.surface import Surface, sample_surface, signed_distances
from cellscan.stages.report.errors import ReportError

LOCAL_FIT_NEIGHBOURS = 6  # CloudCompare's C2C least-squares local model with KNN 6


@dataclass
class Reference:
    """A reference placed in the robot base frame: a triangle mesh, or a cloud with optional normals."""

    path: Path
    mesh: o3d.geometry.TriangleMesh | None
    points: np.ndarray
    normals: np.ndarray | None

    @cached_property
    def surface(self) -> Surface:
        """The mesh prepared once for every distance query and sample of this report."""
        assert self.mesh is not None
        return Surface(self.mesh)

    @property
    def kind(self) -> str:
        """``mesh`` or ``cloud``."""
        return "mesh" if self.mesh is not None else "cloud"


def load_reference(path: Path, base_T_part: np.ndarray) -> Reference:
    """Read a reference (STL/OBJ/PLY mesh, or a PLY/PCD/XYZ cloud) and place it by the part pose.

    Raises:
        ReportError: The file is missing or holds neither triangles nor points.
    """
    if not path.is_file():
        raise ReportError(f"{path}: no such reference file")
    # Open3D warns on stderr when a file holds no triangles; that case is handled below.
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh = o3d.io.read_triangle_mesh(path)
        cloud = None if len(mesh.triangles) else o3d.io.read_point_cloud(path)
    if cloud is None:
        _check_finite(np.asarray(mesh.vertices), path, "vertex")
        mesh.transform(base_T_part)
        mesh.compute_triangle_normals()
        return Reference(path, mesh, np.asarray(mesh.vertices), None)
    if not len(cloud.points):
        raise ReportError(f"{path}: holds no triangles and no points; expected a mesh (STL) or a cloud (PLY)")
    _check_finite(np.asarray(cloud.points), path, "point")
    cloud.transform(base_T_part)
    normals = np.asarray(cloud.normals) if cloud.has_normals() else None
    return Reference(path, None, np.asarray(cloud.points), normals)


def _check_finite(points: np.ndarray, path: Path, what: str) -> None:
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise ReportError(
            f"{path}: {int(bad.sum())} {what}(s) of {len(points)} have non-finite coordinates "
            f"(the first is {what} {int(np.flatnonzero(bad)[0])}); expected a clean reference"
        )


def deviations(points: np.ndarray, reference: Reference) -> tuple[np.ndarray, bool]:
    """Deviation of each point from the reference (m) and whether it is signed.

    Mesh: signed point-to-triangle distance (positive on the side the normals face). Cloud: distance
    to the least-squares plane of the 6 reference points around the nearest one (CloudCompare's C2C
    least-squares local model), signed when the reference has normals, unsigned otherwise.
    """
    if reference.mesh is not None:
        return signed_distances(points, reference.surface), True
    # As CloudCompare's C2C least-squares local model: the plane through the 6 reference points around
    # the nearest reference point (its k nearest, itself included).
    k = min(LOCAL_FIT_NEIGHBOURS, len(reference.points))
    tree = cKDTree(reference.points)
    _, nearest = tree.query(points, k=1)
    _, index = tree.query(reference.points[nearest], k=k)
    index = index.reshape(len(points), k)
    neighbours = reference.points[index]
    centre = neighbours.mean(axis=1)
    spread = neighbours - centre[:, None, :]
    _, vectors = np.linalg.eigh(np.einsum("nki,nkj->nij", spread, spread))
    normal = vectors[:, :, 0]
    distance = np.einsum("ij,ij->i", points - centre, normal)
    if reference.normals is None:
        return np.abs(distance), False
    flip = np.einsum("ij,ij->i", normal, reference.normals[index].mean(axis=1)) < 0
    return np.where(flip, -distance, distance), True


def best_fit(points: np.ndarray, reference: Reference, max_distance_m: float) -> np.ndarray:
    """The rigid transform (4x4) that best aligns the points to the reference (point-to-plane ICP)."""
    target = o3d.geometry.PointCloud()
    if reference.mesh is not None:
        samples, normals = sample_surface(reference.surface, max(50_000, 2 * len(points)), seed=0)
        target.points, target.normals = (
            o3d.utility.Vector3dVector(samples),
            o3d.utility.Vector3dVector(normals),
        )
    else:
        target.points = o3d.utility.Vector3dVector(reference.points)
        target.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(LOCAL_FIT_NEIGHBOURS * 2))
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    result = o3d.pipelines.registration.registration_icp(
        source,
        target,
        max_distance_m,
        np.eye(4),
        o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(
            relative_fitness=1e-9, relative_rmse=1e-9, max_iteration=60
        ),
    )
    return np.asarray(result.transformation, dtype=np.float64)


def statistics(deviation: np.ndarray, tolerance_m: float) -> dict[str, float]:
    """The report's statistics in millimetres (mean and std signed; percentiles and max of |d|)."""
    if not len(deviation):
        raise ReportError("no point lies within the comparison distance of the reference")
    magnitude = np.abs(deviation)
    mm = 1e3
    return {
        "mean_mm": float(deviation.mean() * mm),
        "mean_abs_mm": float(magnitude.mean() * mm),
        "rms_mm": float(np.sqrt(np.mean(deviation**2)) * mm),
        "std_mm": float(deviation.std() * mm),
        "p50_mm": float(np.percentile(magnitude, 50) * mm),
        "p95_mm": float(np.percentile(magnitude, 95) * mm),
        "p99_mm": float(np.percentile(magnitude, 99) * mm),
        "max_mm": float(magnitude.max() * mm),
        "within_tolerance": float(np.mean(magnitude <= tolerance_m)),
    }
