"""Scenes of the simulated cell: four test parts, the calibration table and accuracy artefacts.

Every scene is a triangle mesh in its own part frame: metres, z up, the origin at the centre of the bottom
face (the face that rests on the table, whose top is z = 0 in that frame). :func:`generate` builds a scene
from code (open3d primitives plus extruded outlines and height fields; deterministic), and the shipped
binary STL files in ``recordings/data/scenes/<name>.stl`` are what :func:`write_all` writes, so :func:`load`
gives the same mesh without rebuilding it (on another CPU qhull may cut a flat cap's co-circular points
into other triangles of the same surface; the shipped files, not a rebuild, feed every simulation).
Regenerate them after changing a scene with::

    .venv/bin/python -c "from cellscan.recordings.sim.scenes import write_all, scene_path; \\
        write_all(scene_path('table').parent)"

The parts are inspired by the seed paper's test parts A-D (Malhan et al. 2022, Fig. 6) and have their
bounding boxes exactly (x by y by z): A 300 x 600 x 300 mm, B 440 x 870 x 125 mm, C 570 x 830 x 95 mm,
D 140 x 340 x 85 mm. open3d has no CSG, so holes are open tubes (bores), holes through extruded plates or
pockets framed by raised rims; overlapping primitives leave hidden inner faces, which renderers and ray
casting ignore. The artefacts follow VDI/VDE 2634 part 3: a 50 mm sphere, a ball bar (two 25 mm spheres
200 mm apart) and a 300 x 300 x 10 mm flat plate; :attr:`SceneInfo.truth` holds their nominal values.
Vertices are rounded to float32 before they are stored, so a loaded STL equals the generated mesh.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt
import open3d as o3d
from scipy.spatial import Delaunay

from cellscan.recordings.sim.choices import SCENES
from cellscan.recordings.sim.errors import SceneError

Array = npt.NDArray[np.float64]
Mesh = o3d.geometry.TriangleMesh

SCENE_DIR: Path = Path(__file__).parents[1] / "data" / "scenes"

_CIRCLE_N = 48  # points on a circle: a multiple of 4 puts vertices on the bounding box
_SPHERE_RES = 20
_TORUS_RES = (48, 16)


@dataclass(frozen=True)
class SceneInfo:
    """What a scene is and what is known about it exactly.

    Attributes:
        name: Scene name (one of :data:`~cellscan.recordings.sim.choices.SCENES`).
        description: One sentence.
        bbox_m: Extent along x, y, z of the part frame (m).
        features: Geometric features a scan should resolve.
        truth: Nominal values for accuracy checks (metres), e.g. ``radius_m`` of the sphere.
    """

    name: str
    description: str
    bbox_m: tuple[float, float, float]
    features: tuple[str, ...]
    truth: dict[str, float] = field(default_factory=dict)


_INFO: dict[str, SceneInfo] = {
    "part_a": SceneInfo(
        "part_a",
        "Tall housing: drilled base plate, stepped block under a cylindrical vault, bored tower with bolts.",
        (0.300, 0.600, 0.300),
        (
            "base plate with six 24 mm through-holes",
            "step block (120 mm) topped by a cylindrical vault (R 100 mm)",
            "side ledge (60 mm step)",
            "hollow tower (R 90 mm, bore R 55 mm, 245 mm deep) with a torus fillet at its foot",
            "ring of six bolt heads on the tower top",
            "spherical dome (R 30 mm) and a rib",
        ),
        {"top_z_m": 0.300, "tower_bore_radius_m": 0.055, "plate_hole_radius_m": 0.012},
    ),
    "part_b": SceneInfo(
        "part_b",
        "Long cover: drilled plate carrying a ribbed cylindrical vault, bosses, a torus and a framed pocket.",
        (0.440, 0.870, 0.125),
        (
            "base plate with six 30 mm through-holes",
            "cylindrical vault (R 180 mm) along y with three stiffener rings (R 195 mm)",
            "four bored bosses (R 30 mm, bore R 16 mm)",
            "torus (R 45 mm, tube 12 mm) half sunk in the plate",
            "rectangular pocket (160 x 50 x 30 mm) inside a raised rim",
        ),
        {"top_z_m": 0.125, "vault_radius_m": 0.180, "boss_bore_radius_m": 0.016},
    ),
    "part_c": SceneInfo(
        "part_c",
        "Freeform panel: a wavy height-field surface with rails, bored bosses, a dome, a torus and a rib.",
        (0.570, 0.830, 0.095),
        (
            "freeform top surface (two cosine bulges plus a diagonal ripple)",
            "two side rails (30 mm wide, 80 mm high)",
            "five bored bosses (R 35 mm) whose bores end at the panel surface (blind pockets)",
            "spherical dome (R 40 mm), torus rim (R 50 mm) and a cylindrical rib (R 12 mm)",
        ),
        {"top_z_m": 0.095, "boss_bore_radius_m": 0.020},
    ),
    "part_d": SceneInfo(
        "part_d",
        "Small link: stadium plate with two through-bored bosses, a rounded web and two knobs.",
        (0.140, 0.340, 0.085),
        (
            "stadium-shaped base plate (round ends R 70 mm)",
            "two bosses (R 50 mm) with 56 mm through-bores",
            "web with a cylindrical top (R 20 mm)",
            "two spherical knobs (R 15 mm) and torus fillets at the boss feet",
        ),
        {"top_z_m": 0.085, "bore_radius_m": 0.028, "bore_distance_m": 0.220},
    ),
    "table": SceneInfo(
        "table",
        "Calibration scene: the bare table, a 2 x 2 m slab whose top face is z = 0.",
        (2.0, 2.0, 0.02),
        ("plane z = 0",),
        {"top_z_m": 0.0, "flatness_m": 0.0},
    ),
    "sphere": SceneInfo(
        "sphere",
        "Probing artefact: a 50 mm sphere resting on the table.",
        (0.050, 0.050, 0.050),
        ("sphere",),
        {"radius_m": 0.025, "centre_z_m": 0.025},
    ),
    "ball_bar": SceneInfo(
        "ball_bar",
        "Sphere-spacing artefact: two 25 mm spheres 200 mm apart on an 8 mm rod, along x.",
        (0.225, 0.025, 0.025),
        ("two spheres", "rod"),
        {"centre_distance_m": 0.200, "sphere_radius_m": 0.0125, "centre_z_m": 0.0125},
    ),
    "plate": SceneInfo(
        "plate",
        "Flatness artefact: a 300 x 300 x 10 mm plate.",
        (0.300, 0.300, 0.010),
        ("plane z = 0.01",),
        {"top_z_m": 0.010, "flatness_m": 0.0},
    ),
}


# --------------------------------------------------------------------------------------------------
# Public API


def scene_info(name: str) -> SceneInfo:
    """Describe a scene.

    Args:
        name: One of :data:`SCENES`.

    Returns:
        The scene's description, bounding box, features and truth.

    Raises:
        SceneError: The name is unknown.
    """
    _check(name)
    return _INFO[name]


def scene_path(name: str) -> Path:
    """Path of a scene's shipped STL file (``recordings/data/scenes/<name>.stl``).

    Raises:
        SceneError: The name is unknown.
    """
    _check(name)
    return SCENE_DIR / f"{name}.stl"


def generate(name: str) -> Mesh:
    """Build a scene's mesh from code (deterministic, float32-exact vertices, vertex normals computed).

    Args:
        name: One of :data:`SCENES`.

    Returns:
        The mesh in the part frame (m).

    Raises:
        SceneError: The name is unknown.
    """
    _check(name)
    return _finish(_BUILDERS[name]())


def load(name: str) -> Mesh:
    """Read a scene's shipped STL file.

    Args:
        name: One of :data:`SCENES`.

    Returns:
        The mesh in the part frame (m), with shared vertices and vertex normals.

    Raises:
        SceneError: The name is unknown, or the file is missing or holds no triangles.
    """
    path = scene_path(name)
    if not path.is_file():
        raise SceneError(
            f"{path}: mesh of scene {name!r} is missing; "
            "regenerate it with cellscan.recordings.sim.scenes.write_all"
        )
    mesh = o3d.io.read_triangle_mesh(path)
    if len(mesh.triangles) == 0:
        raise SceneError(f"{path}: not a readable STL mesh of scene {name!r} (no triangles)")
    # STL repeats each vertex per triangle; merging the exact float32 copies restores the shared vertices.
    mesh.remove_duplicated_vertices()
    mesh.compute_vertex_normals()
    return mesh


def write_all(folder: Path) -> None:
    """Regenerate every scene as binary STL ``<folder>/<name>.stl``.

    Raises:
        SceneError: A file cannot be written.
    """
    folder.mkdir(parents=True, exist_ok=True)
    for name in SCENES:
        path = folder / f"{name}.stl"
        if not o3d.io.write_triangle_mesh(path, generate(name), write_ascii=False):
            raise SceneError(f"{path}: cannot write the mesh of scene {name!r}")


def place(mesh: Mesh, base_T_part: npt.ArrayLike) -> Mesh:
    """Return a copy of ``mesh`` (in the part frame) moved into the robot base frame.

    Args:
        mesh: Mesh in the part frame.
        base_T_part: (4, 4) pose of the part frame in the base frame.

    Returns:
        A new, transformed mesh; ``mesh`` is unchanged.
    """
    moved = o3d.geometry.TriangleMesh(mesh)
    moved.transform(np.asarray(base_T_part, dtype=np.float64))
    return moved


def _check(name: str) -> None:
    if name not in _INFO:
        raise SceneError(f"unknown scene {name!r}; expected one of {', '.join(SCENES)}")


def _finish(mesh: Mesh) -> Mesh:
    # Rounding to float32 first makes the generated vertices exactly what binary STL stores.
    mesh.vertices = o3d.utility.Vector3dVector(np.asarray(mesh.vertices, dtype=np.float32).astype(np.float64))
    mesh.remove_duplicated_vertices()
    mesh.remove_duplicated_triangles()
    mesh.remove_degenerate_triangles()
    mesh.remove_unreferenced_vertices()
    mesh.compute_vertex_normals()
    return mesh


# --------------------------------------------------------------------------------------------------
# Primitives (all in metres, closed surfaces with outward normals)


def _mesh(vertices: Array, triangles: npt.NDArray[np.int64]) -> Mesh:
    mesh = o3d.geometry.TriangleMesh()
    mesh.vertices = o3d.utility.Vector3dVector(vertices)
    mesh.triangles = o3d.utility.Vector3iVector(triangles.astype(np.int32))
    return mesh


def _moved(mesh: Mesh, offset: npt.ArrayLike) -> Mesh:
    mesh.translate(np.asarray(offset, dtype=np.float64))
    return mesh


def _box(lo: Sequence[float], hi: Sequence[float]) -> Mesh:
    size = np.subtract(hi, lo)
    return _moved(Mesh.create_box(float(size[0]), float(size[1]), float(size[2])), lo)


def _cylinder(radius: float, z0: float, z1: float, xy: Sequence[float] = (0.0, 0.0)) -> Mesh:
    cyl = Mesh.create_cylinder(radius=radius, height=z1 - z0, resolution=_CIRCLE_N, split=1)
    return _moved(cyl, (xy[0], xy[1], (z0 + z1) / 2))


def _rod(radius: float, start: Sequence[float], end: Sequence[float]) -> Mesh:
    """Solid cylinder between two points along a coordinate axis."""
    a, b = np.asarray(start, float), np.asarray(end, float)
    axis = int(np.argmax(np.abs(b - a)))
    cyl = Mesh.create_cylinder(
        radius=radius, height=float(np.linalg.norm(b - a)), resolution=_CIRCLE_N, split=1
    )
    # Cyclic axis permutations are rotations (det +1), so normals keep pointing out.
    turn = {0: [[0, 0, 1], [1, 0, 0], [0, 1, 0]], 1: [[0, 1, 0], [0, 0, 1], [1, 0, 0]], 2: np.eye(3)}[axis]
    cyl.rotate(np.asarray(turn, float), center=(0.0, 0.0, 0.0))
    return _moved(cyl, (a + b) / 2)


def _sphere(radius: float, centre: Sequence[float], resolution: int = _SPHERE_RES) -> Mesh:
    return _moved(Mesh.create_sphere(radius=radius, resolution=resolution), centre)


def _torus(ring_radius: float, tube_radius: float, centre: Sequence[float]) -> Mesh:
    radial, tubular = _TORUS_RES
    torus = Mesh.create_torus(
        torus_radius=ring_radius,
        tube_radius=tube_radius,
        radial_resolution=radial,
        tubular_resolution=tubular,
    )
    return _moved(torus, centre)


def _circle(radius: float, centre: Sequence[float] = (0.0, 0.0), n: int = _CIRCLE_N) -> Array:
    """Counter-clockwise polygon of ``n`` points on a circle, starting at angle 0."""
    angle = 2 * np.pi * np.arange(n) / n
    return np.column_stack([centre[0] + radius * np.cos(angle), centre[1] + radius * np.sin(angle)])


def _rectangle(lo: Sequence[float], hi: Sequence[float], step: float = 0.05) -> Array:
    """Counter-clockwise rectangle with edges subdivided (keeps Delaunay triangles away from slivers)."""
    corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    points = []
    for a, b in zip(corners, np.roll(corners, -1, axis=0), strict=True):
        count = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        points.append(a + np.outer(np.arange(count) / count, b - a))
    return np.vstack(points)


def _segment(radius: float, centre: Sequence[float], chord_y: float, n: int = _CIRCLE_N) -> Array:
    """Counter-clockwise circular segment: the part of a circle above the line y = chord_y."""
    half = np.arcsin((chord_y - centre[1]) / radius)
    angle = np.linspace(half, np.pi - half, n + 1)  # odd count: the apex is a vertex
    return np.column_stack([centre[0] + radius * np.cos(angle), centre[1] + radius * np.sin(angle)])


def _stadium(half_width: float, centre_y: float, n: int = _CIRCLE_N) -> Array:
    """Counter-clockwise stadium: semicircles of radius ``half_width`` centred at y = +-centre_y."""
    angle = np.linspace(0.0, np.pi, n // 2 + 1)
    top = np.column_stack([half_width * np.cos(angle), centre_y + half_width * np.sin(angle)])
    return np.vstack([top, -top])


def _walls(loop: Array, z0: Array, z1: Array) -> tuple[Array, npt.NDArray[np.int64]]:
    """Side quads of a closed loop; outward when the loop runs counter-clockwise around material."""
    n = len(loop)
    bottom = np.column_stack([loop, z0])
    top = np.column_stack([loop, z1])
    i = np.arange(n)
    j = (i + 1) % n
    quads = np.column_stack([i, j, n + j, n + i])
    triangles = np.vstack([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    return np.vstack([bottom, top]), triangles


def _inside_convex(polygon: Array, points: Array) -> npt.NDArray[np.bool_]:
    edge = np.roll(polygon, -1, axis=0) - polygon
    rel = points[:, None, :] - polygon[None, :, :]
    cross = edge[None, :, 0] * rel[:, :, 1] - edge[None, :, 1] * rel[:, :, 0]
    return np.asarray(np.all(cross > -1e-12, axis=1))


def _prism(outline: Array, z0: float, z1: float, holes: Sequence[Array] = ()) -> Mesh:
    """Extrude a convex counter-clockwise outline with convex holes from z0 to z1.

    The caps are a Delaunay triangulation of the boundary points, less the triangles whose centroid lies
    outside the outline or inside a hole; with densely sampled convex boundaries no triangle crosses one.
    """
    points = np.vstack([outline, *holes])
    simplices = Delaunay(points).simplices
    centroids = points[simplices].mean(axis=1)
    keep = _inside_convex(outline, centroids)
    for hole in holes:
        keep &= ~_inside_convex(hole, centroids)
    tri = simplices[keep]
    a, b, c = points[tri[:, 0]], points[tri[:, 1]], points[tri[:, 2]]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    tri = np.where((area < 0)[:, None], tri[:, [0, 2, 1]], tri)[np.abs(area) > 1e-14]
    n = len(points)
    vertices = [np.column_stack([points, np.full(n, z0)]), np.column_stack([points, np.full(n, z1)])]
    triangles = [tri[:, [0, 2, 1]], tri + n]
    offset = 2 * n
    for loop in [outline, *(hole[::-1] for hole in holes)]:  # holes run clockwise: walls face the hole
        wall_v, wall_t = _walls(loop, np.full(len(loop), z0), np.full(len(loop), z1))
        vertices.append(wall_v)
        triangles.append(wall_t + offset)
        offset += len(wall_v)
    return _mesh(np.vstack(vertices), np.vstack(triangles))


def _tube(r_out: float, r_in: float, z0: float, z1: float, xy: Sequence[float]) -> Mesh:
    return _prism(_circle(r_out, xy), z0, z1, [_circle(r_in, xy, _CIRCLE_N)])


def _vault(section: Array, a0: float, a1: float, along: str) -> Mesh:
    """Extrude a section drawn in (horizontal, z) from a0 to a1 along the x or y axis."""
    prism = _prism(section, a0, a1)
    # Map the prism's (u, v, w) = (horizontal, z, along) onto the part axes with a proper rotation.
    turn = [[0, 0, 1], [1, 0, 0], [0, 1, 0]] if along == "x" else [[1, 0, 0], [0, 0, -1], [0, 1, 0]]
    prism.rotate(np.asarray(turn, float), center=(0.0, 0.0, 0.0))
    if along == "y":
        prism.translate((0.0, a0 + a1, 0.0))  # w -> -y flips the span; move it back onto [a0, a1]
    return prism


def _heightfield(
    lo: Sequence[float], hi: Sequence[float], height: Callable[[Array, Array], Array], n: int
) -> Mesh:
    """Solid block from z = 0 up to z = height(x, y) over a rectangle, ``n`` cells along the longer side."""
    size = np.subtract(hi, lo)
    nx, ny = (max(2, round(n * s / float(size.max()))) for s in size)
    xs, ys = np.linspace(lo[0], hi[0], nx + 1), np.linspace(lo[1], hi[1], ny + 1)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    gz = height(gx, gy)
    grid = np.arange((nx + 1) * (ny + 1)).reshape(nx + 1, ny + 1)
    v00, v10, v11, v01 = grid[:-1, :-1], grid[1:, :-1], grid[1:, 1:], grid[:-1, 1:]
    cells = np.column_stack([v00.ravel(), v10.ravel(), v11.ravel(), v01.ravel()])
    top = np.vstack([cells[:, [0, 1, 2]], cells[:, [0, 2, 3]]])
    count = grid.size
    vertices = [
        np.column_stack([gx.ravel(), gy.ravel(), gz.ravel()]),
        np.column_stack([gx.ravel(), gy.ravel(), np.zeros(count)]),
    ]
    triangles = [top, top[:, [0, 2, 1]] + count]
    ring = np.concatenate([grid[:, 0], grid[-1, 1:], grid[-2::-1, -1], grid[0, -2:0:-1]])  # counter-clockwise
    loop = np.column_stack([gx.ravel()[ring], gy.ravel()[ring]])
    wall_v, wall_t = _walls(loop, np.zeros(len(ring)), gz.ravel()[ring])
    vertices.append(wall_v)
    triangles.append(wall_t + 2 * count)
    return _mesh(np.vstack(vertices), np.vstack(triangles))


def _union(*meshes: Mesh) -> Mesh:
    out = o3d.geometry.TriangleMesh()
    for mesh in meshes:
        out += mesh
    return out


# --------------------------------------------------------------------------------------------------
# Scenes


def _part_a() -> Mesh:
    holes = [_circle(0.012, (x, y), 24) for x in (-0.11, 0.11) for y in (-0.26, 0.0, 0.26)]
    bolts = [
        _cylinder(0.008, 0.285, 0.300, (0.0725 * np.cos(a), 0.15 + 0.0725 * np.sin(a)))
        for a in np.arange(6) * np.pi / 3 + np.pi / 6
    ]
    return _union(
        _prism(_rectangle((-0.15, -0.30), (0.15, 0.30)), 0.0, 0.04, holes),
        _box((-0.15, -0.30, 0.04), (0.15, -0.02, 0.16)),
        _vault(_segment(0.10, (-0.16, 0.13), 0.16), -0.15, 0.15, "x"),
        _box((-0.15, 0.0, 0.04), (-0.10, 0.30, 0.10)),
        _tube(0.09, 0.055, 0.04, 0.285, (0.0, 0.15)),
        _torus(0.09, 0.015, (0.0, 0.15, 0.04)),
        _box((-0.01, -0.02, 0.04), (0.01, 0.065, 0.14)),
        _sphere(0.03, (0.105, 0.26, 0.04)),
        *bolts,
    )


def _part_b() -> Mesh:
    holes = [_circle(0.015, (x, y), 24) for x in (-0.18, 0.18) for y in (-0.39, 0.0, 0.39)]
    rings = [_vault(_segment(0.195, (0.0, -0.07), 0.03), y - 0.01, y + 0.01, "y") for y in (-0.2, 0.0, 0.2)]
    bosses = [_tube(0.03, 0.016, 0.03, 0.075, (x, y)) for x in (-0.185, 0.185) for y in (-0.2, 0.2)]
    rim = [
        _box((-0.10, -0.415, 0.03), (0.10, -0.395, 0.06)),
        _box((-0.10, -0.345, 0.03), (0.10, -0.325, 0.06)),
        _box((-0.10, -0.395, 0.03), (-0.08, -0.345, 0.06)),
        _box((0.08, -0.395, 0.03), (0.10, -0.345, 0.06)),
    ]
    return _union(
        _prism(_rectangle((-0.22, -0.435), (0.22, 0.435)), 0.0, 0.03, holes),
        _vault(_segment(0.18, (0.0, -0.07), 0.03), -0.30, 0.30, "y"),
        *rings,
        *bosses,
        _torus(0.045, 0.012, (0.0, 0.37, 0.03)),
        *rim,
    )


def _panel_height(x: Array, y: Array) -> Array:
    bulge = 0.02 * np.cos(np.pi * x / 0.57) * np.cos(np.pi * y / 0.83)
    return np.asarray(0.045 + bulge + 0.008 * np.sin(2 * np.pi * (x + y) / 0.4), dtype=np.float64)


def _part_c() -> Mesh:
    bosses = [
        _tube(0.035, 0.02, 0.0, 0.095, xy)
        for xy in [(0, 0), (-0.15, -0.25), (0.15, -0.25), (-0.15, 0.25), (0.15, 0.25)]
    ]
    return _union(
        _heightfield((-0.285, -0.415), (0.285, 0.415), _panel_height, 70),
        _box((-0.285, -0.415, 0.0), (-0.255, 0.415, 0.08)),
        _box((0.255, -0.415, 0.0), (0.285, 0.415, 0.08)),
        *bosses,
        _torus(0.05, 0.012, (0.0, 0.0, 0.06)),
        _sphere(0.04, (-0.12, 0.0, 0.045)),
        _rod(0.012, (0.12, -0.18, 0.065), (0.12, 0.18, 0.065)),
    )


def _part_d() -> Mesh:
    bores = [_circle(0.028, (0.0, y)) for y in (-0.11, 0.11)]
    return _union(
        _prism(_stadium(0.07, 0.10), 0.0, 0.02, bores),
        *(_tube(0.05, 0.028, 0.02, 0.085, (0.0, y)) for y in (-0.11, 0.11)),
        *(_torus(0.05, 0.008, (0.0, y, 0.02)) for y in (-0.11, 0.11)),
        _box((-0.02, -0.065, 0.02), (0.02, 0.065, 0.05)),
        _rod(0.02, (0.0, -0.065, 0.05), (0.0, 0.065, 0.05)),
        *(_sphere(0.015, (x, 0.0, 0.02)) for x in (-0.045, 0.045)),
    )


def _table() -> Mesh:
    return _box((-1.0, -1.0, -0.02), (1.0, 1.0, 0.0))


def _artefact_sphere() -> Mesh:
    return _sphere(0.025, (0.0, 0.0, 0.025), resolution=40)


def _ball_bar() -> Mesh:
    r = 0.0125
    return _union(
        _sphere(r, (-0.1, 0.0, r), resolution=30),
        _sphere(r, (0.1, 0.0, r), resolution=30),
        _rod(0.004, (-0.1, 0.0, r), (0.1, 0.0, r)),
    )


def _plate() -> Mesh:
    return _box((-0.15, -0.15, 0.0), (0.15, 0.15, 0.01))


_BUILDERS: dict[str, Callable[[], Mesh]] = {
    "part_a": _part_a,
    "part_b": _part_b,
    "part_c": _part_c,
    "part_d": _part_d,
    "table": _table,
    "sphere": _artefact_sphere,
    "ball_bar": _ball_bar,
    "plate": _plate,
}
