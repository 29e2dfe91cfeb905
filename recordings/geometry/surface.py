"""Triangle meshes ready for distance queries: unsigned and signed point-to-triangle distances, sampling.

Distances are point-to-triangle: Open3D's ``RaycastingScene`` (Embree, float32, mesh and queries moved
by the mesh's bounding-box centre) finds the closest triangle, and the distance is recomputed exactly in
float64 among that triangle's neighbours (:mod:`cellscan.recordings.geometry.exact`): Embree's float32
closest point loses tens of micrometres on long thin triangles.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from cellscan.recordings.geometry.errors import GeometryError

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
        from cellscan.recordings.geometry.exact import neighbourhoods, refine

        finite = np.isfinite(points).all(axis=1)
        if not finite.all():
            # Embree returns no triangle for a NaN query, and the exact refinement would index with it.
            raise GeometryError(
                f"{int((~finite).sum())} of {len(points)} points have non-finite coordinates "
                f"(the first is point {int(np.flatnonzero(~finite)[0])}); expected finite points in metres"
            )
        if self._rings is None:
            self._rings = neighbourhoods(self.triangles, len(self.vertices))
        seeds = (
            self.scene.compute_closest_points(self.query(points))["primitive_ids"].numpy().astype(np.int64)
        )
        return refine(
            np.ascontiguousarray(points, dtype=np.float64), seeds, self.vertices, self.triangles, *self._rings
        )

    def first_hits(self, origin: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Distance (m) along each unit direction from ``origin`` to the first triangle hit (inf if none)."""
        rays = np.concatenate([np.broadcast_to(origin - self.centre, directions.shape), directions], 1)
        return np.asarray(self.scene.cast_rays(_tensor(rays, o3c.float32))["t_hit"].numpy())

    def query(self, points: np.ndarray) -> o3c.Tensor:
        """Points (N, 3) as a recentred float32 tensor."""
        return _tensor(np.asarray(points, dtype=np.float64).reshape(-1, 3) - self.centre, o3c.float32)


def as_surface(mesh: MeshLike | Surface) -> Surface:
    """The mesh as a :class:`Surface` (built once; a Surface is returned as it is)."""
    return mesh if isinstance(mesh, Surface) else Surface(mesh)


def surface_distances(points: np.ndarray, mesh: MeshLike | Surface) -> np.ndarray:
    """Unsigned distance (m) from each point to the nearest triangle of ``mesh``.

    Args:
        points: (N, 3) points, metres, in the mesh's frame.
        mesh: The true surface (legacy or tensor Open3D mesh).

    Returns:
        (N,) float64 distances (computed in float32 after recentring; see the module docstring).
    """
    surface = as_surface(mesh)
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
    surface = as_surface(mesh)
    if len(points) == 0:
        return np.empty(0, dtype=np.float64)
    distance, closest, _, normal = surface.exact(points)
    if surface.watertight:
        inside = surface.scene.compute_signed_distance(surface.query(points)).numpy() < 0
        return np.asarray(np.where(inside, -distance, distance))
    side = np.einsum("ij,ij->i", np.asarray(points, dtype=np.float64) - closest, normal)
    return np.asarray(np.where(side < 0, -distance, distance))


def sample_surface(mesh: MeshLike | Surface, samples: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Points uniformly distributed over the mesh's area, with their triangles' unit normals.

    numpy's generator instead of Open3D's ``sample_points_uniformly``: that one draws from a global
    random state, so its samples depend on whatever else used it before.

    Returns:
        (samples, 3) points and (samples, 3) normals.
    """
    return _sample(as_surface(mesh), samples, seed)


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
