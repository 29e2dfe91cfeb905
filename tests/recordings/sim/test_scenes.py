"""Tests of the simulated cell's scenes (cellscan.recordings.sim.scenes)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d
import pytest

from cellscan.recordings.errors import RecordingError
from cellscan.recordings.sim import scenes
from cellscan.recordings.sim.choices import SCENES
from cellscan.recordings.sim.errors import SceneError
from cellscan.recordings.sim.synthetic import pose

# facts.md: part bounding boxes (mm), x by y by z.
FACTS_BBOX_MM = {
    "part_a": (300.0, 600.0, 300.0),
    "part_b": (440.0, 870.0, 125.0),
    "part_c": (570.0, 830.0, 95.0),
    "part_d": (140.0, 340.0, 85.0),
}
MAX_STL_BYTES = 1_500_000


def bounds(mesh: o3d.geometry.TriangleMesh) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(mesh.get_min_bound()), np.asarray(mesh.get_max_bound())


@pytest.fixture(scope="module", params=SCENES)
def name(request: pytest.FixtureRequest) -> str:
    return str(request.param)


def test_every_scene_has_info() -> None:
    assert set(SCENES) == {
        "part_a",
        "part_b",
        "part_c",
        "part_d",
        "table",
        "sphere",
        "ball_bar",
        "plate",
    }
    for scene in SCENES:
        info = scenes.scene_info(scene)
        assert info.name == scene and info.description and info.features


def test_shipped_stl_equals_generated_mesh(name: str) -> None:
    path = scenes.scene_path(name)
    assert path == Path(scenes.__file__).parents[1] / "data" / "scenes" / f"{name}.stl"
    assert path.stat().st_size < MAX_STL_BYTES
    assert path.read_bytes()[:5] != b"solid"  # binary STL, not ASCII
    shipped, built = scenes.load(name), scenes.generate(name)
    assert len(shipped.vertices) == len(built.vertices)
    assert len(shipped.triangles) == len(built.triangles) > 0
    for a, b in zip(bounds(shipped), bounds(built), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-6)
    assert shipped.has_vertex_normals() and shipped.has_triangle_normals()


def test_generate_is_deterministic(name: str) -> None:
    a, b = scenes.generate(name), scenes.generate(name)
    np.testing.assert_array_equal(np.asarray(a.vertices), np.asarray(b.vertices))
    np.testing.assert_array_equal(np.asarray(a.triangles), np.asarray(b.triangles))


def test_bounding_box_matches_info_and_frame_convention(name: str) -> None:
    lo, hi = bounds(scenes.load(name))
    np.testing.assert_allclose(hi - lo, scenes.scene_info(name).bbox_m, atol=1e-4)
    np.testing.assert_allclose((lo[:2] + hi[:2]) / 2, 0.0, atol=1e-6)  # centred in x and y
    expected_bottom = -0.02 if name == "table" else 0.0  # the table's top face is z = 0 instead
    assert lo[2] == pytest.approx(expected_bottom, abs=1e-6)


@pytest.mark.parametrize("part", sorted(FACTS_BBOX_MM))
def test_part_bounding_boxes_match_the_facts_table(part: str) -> None:
    lo, hi = bounds(scenes.load(part))
    np.testing.assert_allclose((hi - lo) * 1000.0, FACTS_BBOX_MM[part], atol=0.1)
    assert len(scenes.scene_info(part).features) >= 4


@pytest.mark.parametrize("part", sorted(FACTS_BBOX_MM))
def test_parts_have_curved_faces_and_several_levels(part: str) -> None:
    mesh = scenes.load(part)
    normals = np.asarray(mesh.triangle_normals)
    # Curved faces give many distinct normal directions, not just the six of a box.
    assert len(np.unique(np.round(normals, 2), axis=0)) > 100
    # Steps, bosses and pockets: upward-facing faces at several heights.
    tri = np.asarray(mesh.triangles)
    z = np.asarray(mesh.vertices)[tri].mean(axis=1)[:, 2]
    levels = np.unique(np.round(z[normals[:, 2] > 0.999], 3))
    assert len(levels) >= 3


def test_sphere_radius_by_fitting() -> None:
    points = np.asarray(scenes.load("sphere").vertices)
    # Linear least squares: |p|^2 = 2 c.p + (r^2 - |c|^2).
    a = np.column_stack([2 * points, np.ones(len(points))])
    solution, *_ = np.linalg.lstsq(a, np.sum(points**2, axis=1), rcond=None)
    centre = solution[:3]
    radius = np.sqrt(solution[3] + centre @ centre)
    truth = scenes.scene_info("sphere").truth
    assert radius == pytest.approx(truth["radius_m"], abs=1e-7)
    np.testing.assert_allclose(centre, [0.0, 0.0, truth["centre_z_m"]], atol=1e-7)


def test_ball_bar_centre_distance() -> None:
    points = np.asarray(scenes.load("ball_bar").vertices)
    truth = scenes.scene_info("ball_bar").truth
    centres = []
    for side in (-1, 1):
        off_rod = np.hypot(points[:, 1], points[:, 2] - truth["centre_z_m"]) > 0.0041
        ball = points[(side * points[:, 0] > 0.05) & off_rod]
        a = np.column_stack([2 * ball, np.ones(len(ball))])
        solution, *_ = np.linalg.lstsq(a, np.sum(ball**2, axis=1), rcond=None)
        centres.append(solution[:3])
        assert np.sqrt(solution[3] + solution[:3] @ solution[:3]) == pytest.approx(
            truth["sphere_radius_m"], abs=1e-6
        )
    assert np.linalg.norm(centres[1] - centres[0]) == pytest.approx(truth["centre_distance_m"], abs=1e-6)


def test_plate_and_table_are_flat() -> None:
    for name, top in (("plate", 0.01), ("table", 0.0)):
        mesh = scenes.load(name)
        z = np.asarray(mesh.vertices)[:, 2]
        assert scenes.scene_info(name).truth["flatness_m"] == 0.0
        assert z.max() == pytest.approx(top, abs=1e-7)
        assert np.all(np.isclose(z, z.max()) | np.isclose(z, z.min()))


def test_place_moves_a_copy() -> None:
    mesh = scenes.load("plate")
    before = np.asarray(mesh.vertices).copy()
    base_T_part = pose((1.1, 0.2, -0.05), (0.0, 0.0, 0.3))
    placed = scenes.place(mesh, base_T_part)
    np.testing.assert_array_equal(np.asarray(mesh.vertices), before)
    expected = before @ base_T_part[:3, :3].T + base_T_part[:3, 3]
    np.testing.assert_allclose(np.asarray(placed.vertices), expected, atol=1e-12)


STL_FACET = np.dtype([("normal", "<f4", 3), ("corners", "<f4", (3, 3)), ("attribute", "<u2")])
SAMPLE_WEIGHTS = np.array([[2.0, 2.0, 2.0], [4.0, 1.0, 1.0], [1.0, 4.0, 1.0], [1.0, 1.0, 4.0]]) / 6.0


def stl_facets(path: Path) -> np.ndarray:
    return np.frombuffer(path.read_bytes(), dtype=STL_FACET, offset=84)


def samples_on(corners: np.ndarray) -> np.ndarray:
    """Four points inside each triangle: its centroid and one towards each corner."""
    points: np.ndarray = np.einsum("sk,fkd->fsd", SAMPLE_WEIGHTS, corners).reshape(-1, 3)
    return points


def only_in(one: np.ndarray, other: np.ndarray) -> np.ndarray:
    """The corners (float64) of the facets of ``one`` that ``other`` lacks, whatever their corner order."""

    def keys(facets: np.ndarray) -> list[bytes]:
        return [
            np.sort(c.view(np.uint32).reshape(3, 3).view("V12"), axis=0).tobytes() for c in facets["corners"]
        ]

    lacking = set(keys(one)) - set(keys(other))
    mask = np.array([key in lacking for key in keys(one)], dtype=bool)
    corners: np.ndarray = one["corners"][mask].astype(np.float64)
    return corners


def covered(points: np.ndarray, triangles: np.ndarray, tolerance: float = 1e-9) -> np.ndarray:
    """Whether each point lies in one of the triangles (float64 barycentric test)."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    normal = np.cross(b - a, c - a)
    area2 = np.einsum("td,td->t", normal, normal)
    inside = np.zeros(len(points), dtype=bool)
    for i, p in enumerate(points):
        off_plane = np.abs(np.einsum("td,td->t", p - a, normal)) / np.sqrt(area2)
        u = np.einsum("td,td->t", np.cross(c - b, p - b), normal) / area2
        v = np.einsum("td,td->t", np.cross(a - c, p - c), normal) / area2
        inside[i] = bool(
            np.any((off_plane < tolerance) & (u > -tolerance) & (v > -tolerance) & (u + v < 1 + tolerance))
        )
    return inside


def test_write_all_reproduces_the_shipped_surfaces(tmp_path: Path) -> None:
    # Byte equality is too strict: qhull may cut a flat cap's co-circular points into other triangles
    # on another CPU (last-bit differences in sin and cos). The surface must be the same: as many
    # facets, the same corners, and every facet one mesh alone has inside the other's.
    scenes.write_all(tmp_path / "out")
    for name in SCENES:
        written, shipped = stl_facets(tmp_path / "out" / f"{name}.stl"), stl_facets(scenes.scene_path(name))
        assert len(written) == len(shipped), name
        corners = [np.unique(f["corners"].reshape(-1, 3), axis=0) for f in (written, shipped)]
        np.testing.assert_array_equal(corners[0], corners[1], err_msg=name)
        for one, other in ((written, shipped), (shipped, written)):
            assert covered(samples_on(only_in(one, other)), only_in(other, one)).all(), name


def test_the_surface_check_sees_a_moved_facet() -> None:
    shipped = stl_facets(scenes.scene_path("plate"))
    moved = shipped.copy()
    moved["corners"][0] += 1e-5 * moved["normal"][0]
    samples = samples_on(only_in(moved, shipped))
    assert len(samples) == 4
    assert not covered(samples, only_in(shipped, moved)).any()
    assert covered(samples, moved["corners"].astype(np.float64)).all()


def test_unknown_scene_raises_one_line_error() -> None:
    with pytest.raises(SceneError, match=r"^unknown scene 'part_z'; expected one of part_a, .*plate$"):
        scenes.load("part_z")
    assert issubclass(SceneError, RecordingError)


def test_missing_shipped_mesh_raises(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setattr(scenes, "SCENE_DIR", tmp_path)
    with pytest.raises(
        SceneError, match=r"part_a\.stl: mesh of scene 'part_a' is missing; regenerate"
    ) as info:
        scenes.load("part_a")
    assert "\n" not in str(info.value)
