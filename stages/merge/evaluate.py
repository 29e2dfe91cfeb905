"""Accuracy of a merged cloud against the true scene: distances, coverage and honesty of error bounds.

Distances are point-to-triangle: Open3D's ``RaycastingScene`` (Embree, float32, mesh and queries moved
by the mesh's bounding-box centre) finds the closest triangle, and the distance is recomputed exactly in
float64 among that triangle's neighbours (:mod:`cellscan.stages.merge.exact`): Embree's float32
closest point loses tens of micrometres on long thin triangles.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from cellscan.recordings.camera import CameraIntrinsics

o3c = o3d.core
MeshLike = o3d.geometry.TriangleMesh | o3d.t.geometry.TriangleMesh
_CPU = o3c.Device("CPU:0")


def _tensor(array: np.ndarray, dtype: o3c.Dtype) -> o3c.Tensor:
    """An Open3D CPU tensor owning a copy of ``array`` converted to ``dtype``."""
    return o3c.Tensor(np.ascontiguousarray(array), dtype, _CPU)


class Surface:
    """A mesh ready for distance queries (ray-casting scene, recentred; exact refinement tables).

    Build it once per mesh and pass it where a mesh is expected: the scene and the neighbour rings are
    the costly part of a query.
    """

    def __init__(self, mesh: MeshLike) -> None:
        legacy = mesh.to_legacy() if isinstance(mesh, o3d.t.geometry.TriangleMesh) else mesh
        self.vertices = np.asarray(legacy.vertices, dtype=np.float64)
        self.triangles = np.asarray(legacy.triangles, dtype=np.int64)
        if len(self.triangles) == 0:
            raise ValueError("the mesh has no triangles")
        self.watertight = bool(legacy.is_watertight())
        self.centre = (self.vertices.min(axis=0) + self.vertices.max(axis=0)) / 2
        self.scene = o3d.t.geometry.RaycastingScene()
        # Tensors that own copies: the scene may keep pointers to them, so they live as long as it does.
        self._arrays = (
            _tensor(self.vertices - self.centre, o3c.float32),
            _tensor(self.triangles, o3c.uint32),
        )
        self.scene.add_triangles(*self._arrays)
        self._rings: tuple[np.ndarray, np.ndarray] | None = None

    def exact(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Exact float64 (distance, closest point, triangle) for each point; see ``exact.py``."""
        from cellscan.stages.merge.exact import neighbourhoods, refine

        if self._rings is None:
            self._rings = neighbourhoods(self.triangles, len(self.vertices))
        seeds = (
            self.scene.compute_closest_points(self.query(points))["primitive_ids"].numpy().astype(np.int64)
        )
        return refine(
            np.ascontiguousarray(points, dtype=np.float64), seeds, self.vertices, self.triangles, *self._rings
        )

    def query(self, points: np.ndarray) -> o3c.Tensor:
        """Points (N, 3) as a recentred float32 tensor."""
        return _tensor(np.asarray(points, dtype=np.float64).reshape(-1, 3) - self.centre, o3c.float32)


def _surface(mesh: MeshLike | Surface) -> Surface:
    return mesh if isinstance(mesh, Surface) else Surface(mesh)


def surface_distances(points: np.ndarray, mesh: MeshLike | Surface) -> np.ndarray:
    """Unsigned distance (m) from each point to the nearest triangle of ``mesh``.

    Args:
        points: (N, 3) points, metres, in the mesh's frame.
        mesh: The true surface (legacy or tensor Open3D mesh).

    Returns:
        (N,) float64 distances (computed in float32 after recentring; see the module docstring).
    """
    surface = _surface(mesh)
    if len(points) == 0:
        return np.empty(0, dtype=np.float64)
    return surface.exact(points)[0]


def signed_distances(points: np.ndarray, mesh: MeshLike | Surface) -> np.ndarray:
    """Signed distance (m) to ``mesh``: positive outside (on the side the triangle normals face).

    A watertight mesh gets Open3D's ``compute_signed_distance`` (inside/outside by ray parity). The
    simulated scenes are not watertight (parts are unions of overlapping solids on a table), so
    otherwise the sign comes from the normal of the closest triangle: ``sign((p - closest) . n)``. That
    is exact on faces and may flip near sharp concave edges, where the closest point sits on an edge
    shared by triangles facing different ways, and inside overlapping solids.

    Args:
        points: (N, 3) points, metres.
        mesh: The true surface, triangles wound counter-clockwise seen from outside.

    Returns:
        (N,) float64 signed distances.
    """
    surface = _surface(mesh)
    if len(points) == 0:
        return np.empty(0, dtype=np.float64)
    distance, closest, _, normal = surface.exact(points)
    if surface.watertight:
        inside = surface.scene.compute_signed_distance(surface.query(points)).numpy() < 0
        return np.asarray(np.where(inside, -distance, distance))
    side = np.einsum("ij,ij->i", np.asarray(points, dtype=np.float64) - closest, normal)
    return np.asarray(np.where(side < 0, -distance, distance))


def accuracy(points: np.ndarray, mesh: MeshLike | Surface) -> dict[str, float]:
    """Summary of the unsigned distances of ``points`` to ``mesh``.

    Returns:
        ``mean_m``, ``rms_m``, ``p95_m``, ``max_m`` (metres; NaN without points) and ``count``.
    """
    return _summary(surface_distances(points, mesh))


def _summary(d: np.ndarray) -> dict[str, float]:
    if len(d) == 0:
        nan = math.nan
        return {"mean_m": nan, "rms_m": nan, "p95_m": nan, "max_m": nan, "count": 0}
    return {
        "mean_m": float(d.mean()),
        "rms_m": float(np.sqrt(np.mean(d**2))),
        "p95_m": float(np.percentile(d, 95)),
        "max_m": float(d.max()),
        "count": len(d),
    }


def sample_surface(mesh: MeshLike | Surface, samples: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Points uniformly distributed over the mesh's area, with their triangles' unit normals.

    numpy's generator instead of Open3D's ``sample_points_uniformly``: that one draws from a global
    random state, so its samples depend on whatever else used it before.

    Returns:
        (samples, 3) points and (samples, 3) normals.
    """
    return _sample(_surface(mesh), samples, seed)


def _sample(s: Surface, samples: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    corners = s.vertices[s.triangles]  # (T, 3, 3)
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    area = np.linalg.norm(cross, axis=1)
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(area), size=samples, p=area / area.sum())
    # Uniform on a triangle: a = 1 - sqrt(r1), b = sqrt(r1) (1 - r2), c = sqrt(r1) r2.
    r1, r2 = rng.random(samples), rng.random(samples)
    root = np.sqrt(r1)
    c = corners[pick]
    points = (
        (1 - root)[:, None] * c[:, 0] + (root * (1 - r2))[:, None] * c[:, 1] + (root * r2)[:, None] * c[:, 2]
    )
    return points, cross[pick] / area[pick][:, None]


def observable_surface(
    mesh: MeshLike | Surface,
    poses: np.ndarray | Sequence[np.ndarray],
    camera: CameraIntrinsics,
    min_range: float,
    max_range: float,
    samples: int = 200_000,
    seed: int = 0,
    stride: int = 10,
    grazing_limit_deg: float = 80.0,
    occlusion_tol_m: float = 0.001,
) -> np.ndarray:
    """Surface samples that at least one of the poses could observe within the acceptable range.

    A sample is observable from a pose when it projects inside the image, its z-depth is within
    ``[min_range, max_range]``, the ray from the camera centre to it is not blocked (the first hit lies
    within ``occlusion_tol_m`` of the sample) and the angle between that ray and the surface normal is at
    most ``grazing_limit_deg`` (either side of the surface: the simulated camera, like Embree, sees both
    sides of a triangle). Only every ``stride``-th pose is tested: at 30 fps and 5 cm/s consecutive
    poses are under 2 mm apart, so every 10th pose (17 mm) loses little and is 10 times faster.

    Args:
        mesh: The true surface, base frame.
        poses: (N, 4, 4) ``base_T_camera`` (optical frame).
        camera: Intrinsics (distortion honoured through pycolmap).
        min_range: Nearest acceptable z-depth, metres.
        max_range: Farthest acceptable z-depth, metres.
        samples: Surface samples drawn (uniform by area, deterministic for a seed).
        seed: Sampling seed.
        stride: Use every ``stride``-th pose.
        grazing_limit_deg: Largest incidence angle.
        occlusion_tol_m: Visibility tolerance of the ray cast.

    Returns:
        (M, 3) observable samples.
    """
    surface = _surface(mesh)
    points, normals = _sample(surface, samples, seed)
    seen = observable(
        surface,
        points,
        normals,
        poses,
        camera,
        min_range,
        max_range,
        stride,
        grazing_limit_deg,
        occlusion_tol_m,
    )
    return np.asarray(points[seen])


def observable(
    surface: Surface,
    points: np.ndarray,
    normals: np.ndarray,
    poses: np.ndarray | Sequence[np.ndarray],
    camera: CameraIntrinsics,
    min_range: float,
    max_range: float,
    stride: int = 10,
    grazing_limit_deg: float = 80.0,
    occlusion_tol_m: float = 0.001,
) -> np.ndarray:
    """Mask of the surface points (with their normals) that a pose observes within range.

    The rules and the arguments are :func:`observable_surface`'s; ``surface`` is the true surface.
    """
    seen = np.zeros(len(points), dtype=bool)
    cos_limit = math.cos(math.radians(grazing_limit_deg))
    for pose in np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)[:: max(1, stride)]:
        todo = np.flatnonzero(~seen)
        if len(todo) == 0:
            break
        candidates = todo[
            _in_view(points[todo], normals[todo], pose, camera, min_range, max_range, cos_limit)
        ]
        seen[candidates[_unoccluded(surface, points[candidates], pose[:3, 3], occlusion_tol_m)]] = True
    return seen


def accuracy_in_range(
    points: np.ndarray,
    surface: Surface,
    poses: np.ndarray | Sequence[np.ndarray],
    camera: CameraIntrinsics,
    min_range: float,
    max_range: float,
    stride: int = 10,
) -> dict[str, float]:
    """:func:`accuracy` of all the points, and of those whose nearest surface point is observable.

    Methods that integrate every depth (TSDF without the range filter) also reconstruct surface that
    no pose sees within the acceptable range, mostly table seen head-on from afar; their mean over
    all their points then mixes in a region the range-filtered methods never output. Restricted to
    the surface that :func:`observable` finds, every method is measured on the same surface.

    Returns:
        :func:`accuracy`'s keys; the same prefixed ``in_range_`` for the observable points; and
        ``in_range_share``, the fraction of the points that are observable.
    """
    distance, keep = np.empty(0), np.zeros(0, dtype=bool)
    if len(points):
        distance, closest, _, normals = surface.exact(points)
        keep = observable(surface, closest, normals, poses, camera, min_range, max_range, stride)
    return {
        **_summary(distance),
        **{f"in_range_{k}": v for k, v in _summary(distance[keep]).items()},
        "in_range_share": float(keep.mean()) if len(keep) else math.nan,
    }


def _in_view(
    points: np.ndarray,
    normals: np.ndarray,
    pose: np.ndarray,
    camera: CameraIntrinsics,
    min_range: float,
    max_range: float,
    cos_limit: float,
) -> np.ndarray:
    """Mask of the points inside the image and range of ``pose``, and not seen too obliquely."""
    rotation, origin = pose[:3, :3], pose[:3, 3]
    local = (points - origin) @ rotation  # R^T (p - o), row-wise
    z = local[:, 2]
    keep = (z >= min_range) & (z <= max_range)
    u, v = _project(camera, local[keep])
    inside = (u >= -0.5) & (u < camera.width - 0.5) & (v >= -0.5) & (v < camera.height - 0.5)
    keep[np.flatnonzero(keep)[~inside]] = False
    ray = points[keep] - origin
    cos = np.abs(np.einsum("ij,ij->i", ray, normals[keep])) / np.linalg.norm(ray, axis=1)
    keep[np.flatnonzero(keep)[cos < cos_limit]] = False
    return np.asarray(keep)


def _project(camera: CameraIntrinsics, local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Image coordinates (ROS convention: pixel centres at integers) of optical-frame points."""
    if not any(camera.distortion):
        return camera.fx * local[:, 0] / local[:, 2] + camera.cx, camera.fy * local[:, 1] / local[
            :, 2
        ] + camera.cy
    uv = np.asarray(camera.colmap_camera().img_from_cam(local, check_cheirality=False)) - 0.5  # COLMAP: +0.5
    return uv[:, 0], uv[:, 1]


def _unoccluded(surface: Surface, points: np.ndarray, origin: np.ndarray, tol_m: float) -> np.ndarray:
    """Mask of the points whose ray from ``origin`` first hits the surface within ``tol_m`` of them."""
    if len(points) == 0:
        return np.zeros(0, dtype=bool)
    direction = points - origin
    length = np.linalg.norm(direction, axis=1)
    rays = np.concatenate(
        [np.broadcast_to(origin - surface.centre, direction.shape), direction / length[:, None]], 1
    )
    hit = surface.scene.cast_rays(_tensor(rays, o3c.float32))["t_hit"].numpy()
    return np.asarray(hit >= length - tol_m)


def coverage(points: np.ndarray, observable: np.ndarray, within_m: float = 0.0015) -> float:
    """Share of the observable samples with an output point within ``within_m`` (NaN without samples)."""
    if len(observable) == 0:
        return math.nan
    if len(points) == 0:
        return 0.0
    distance, _ = cKDTree(points).query(observable, k=1, distance_upper_bound=within_m)
    return float(np.mean(distance <= within_m))


def uncertainty_honesty(true_error: np.ndarray, bound: np.ndarray) -> float:
    """Share of points whose true error magnitude is within their predicted bound.

    Args:
        true_error: (N,) true errors, metres (signed or not; the magnitude is compared).
        bound: (N,) predicted bounds, metres (a 95 % bound should give about 0.95).

    Returns:
        The share, or NaN without points.

    Raises:
        ValueError: The arrays differ in length.
    """
    err, b = np.abs(np.asarray(true_error, dtype=np.float64)), np.asarray(bound, dtype=np.float64)
    if err.shape != b.shape:
        raise ValueError(f"true_error has shape {err.shape} but bound has {b.shape}")
    return float(np.mean(err <= b)) if len(err) else math.nan


def error_vs_n(
    true_error: np.ndarray, n: np.ndarray, bins: int | Sequence[float] = 12
) -> list[tuple[float, float, int]]:
    """Median error magnitude per bin of observation count, for a log-log plot against sqrt(n).

    Args:
        true_error: (N,) true errors, metres.
        n: (N,) observations behind each point (>= 1).
        bins: Number of log-spaced bins between min(n) and max(n), or explicit ascending bin edges
            (each bin holds ``edge[i] <= n < edge[i+1]``, the last one closed).

    Returns:
        ``(median n in the bin, median |error|, points in the bin)`` for every non-empty bin.
    """
    err, counts = np.abs(np.asarray(true_error, dtype=np.float64)), np.asarray(n, dtype=np.float64)
    if err.shape != counts.shape:
        raise ValueError(f"true_error has shape {err.shape} but n has {counts.shape}")
    if len(err) == 0:
        return []
    if isinstance(bins, int):
        lo, hi = max(float(counts.min()), 1.0), max(float(counts.max()), 1.0)
        edges = np.geomspace(lo, hi, bins + 1) if hi > lo else np.array([lo, hi])
    else:
        edges = np.asarray(bins, dtype=np.float64)
    which = np.clip(np.searchsorted(edges, counts, side="right") - 1, 0, len(edges) - 2)
    inside = (counts >= edges[0]) & (counts <= edges[-1])
    rows = []
    for b in range(len(edges) - 1):
        members = inside & (which == b)
        if members.any():
            rows.append(
                (float(np.median(counts[members])), float(np.median(err[members])), int(members.sum()))
            )
    return rows
