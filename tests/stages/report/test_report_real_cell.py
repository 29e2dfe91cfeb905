"""The report on a real cell's scans: background out, coverage of the visible surface, unit and pose
checks, check points and sections, and a simulated defect that fails at its spot."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import open3d as o3d
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from cellscan.recordings.geometry.ply import write_ply
from cellscan.recordings.models.camera import CameraIntrinsics
from cellscan.stages.report import ReportSettings, report
from cellscan.stages.report.background import SupportPlane, separate
from cellscan.stages.report.errors import ReportError
from cellscan.stages.report.inspection import parse_plane, read_check_points
from cellscan.stages.report.sanity import check_pose
from cellscan.stages.report.visibility import Viewpoints, coverage

CUBE = 0.1
CAMERA = CameraIntrinsics(640, 480, 300.0, 300.0, 319.5, 239.5, "plumb_bob", (0.0,) * 5, "optical")


def cube_mesh(scale: float = 1.0) -> o3d.geometry.TriangleMesh:
    mesh = o3d.geometry.TriangleMesh.create_box(CUBE * scale, CUBE * scale, CUBE * scale)
    mesh.compute_triangle_normals()
    return mesh


def face(axis: int, value: float, spacing: float = 0.001, upto: float = CUBE) -> np.ndarray:
    """A grid of points on the cube face where coordinate ``axis`` is ``value``; the next axis runs to ``upto``."""
    g = np.arange(spacing / 2, CUBE, spacing)
    h = np.arange(spacing / 2, upto, spacing)
    a, b = np.meshgrid(g, h, indexing="ij")
    out = np.empty((a.size, 3))
    others = [k for k in range(3) if k != axis]
    out[:, axis], out[:, others[0]], out[:, others[1]] = value, a.ravel(), b.ravel()
    return out


def table(half: float = 0.2, spacing: float = 0.002) -> np.ndarray:
    g = np.arange(-half + CUBE / 2, half + CUBE / 2, spacing) + spacing / 4  # no point on the cube's edges
    a, b = np.meshgrid(g, g)
    return np.column_stack([a.ravel(), b.ravel(), np.zeros(a.size)])


def part_on_table() -> tuple[np.ndarray, np.ndarray]:
    """The cube's top and four sides, and the table around it (not under it); part mask."""
    part = np.concatenate([face(2, CUBE), face(0, 0), face(0, CUBE), face(1, 0), face(1, CUBE)])
    ground = table()
    outside = ~np.all((ground[:, :2] > 0) & (ground[:, :2] < CUBE), axis=1)
    ground = ground[outside]
    return np.concatenate([part, ground]), np.r_[np.ones(len(part), bool), np.zeros(len(ground), bool)]


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """base_T_camera of an optical frame (z forward, y down) at ``eye`` looking at ``target``."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = np.column_stack([x, np.cross(z, x), z]), eye
    return pose


def workspace(tmp_path: Path, points: np.ndarray, poses: list[np.ndarray] | None = None) -> tuple[Path, Path]:
    merge, ingest = tmp_path / "merge", tmp_path / "ingest"
    merge.mkdir()
    write_ply(merge / "cloud.ply", {"x": points[:, 0], "y": points[:, 1], "z": points[:, 2]})
    ingest.mkdir()
    camera = {
        k: [getattr(CAMERA, k)] for k in ("width", "height", "fx", "fy", "cx", "cy", "distortion_model")
    }
    pq.write_table(
        pa.table({**camera, "distortion": [list(CAMERA.distortion)], "frame_id": ["optical"]}),
        ingest / "camera.parquet",
    )
    rows = [p.ravel().tolist() for p in poses or []]
    pq.write_table(
        pa.table({"base_T_camera": pa.array(rows, pa.list_(pa.float64()))}), ingest / "poses.parquet"
    )
    return merge, ingest


def reference_file(tmp_path: Path, scale: float = 1.0) -> Path:
    path = tmp_path / "cube.stl"
    o3d.io.write_triangle_mesh(path, cube_mesh(scale))
    return path


def test_background_removes_the_table_and_keeps_the_part() -> None:
    points, is_part = part_on_table()
    points = points + np.random.default_rng(0).normal(0, 0.0001, points.shape)
    mesh = cube_mesh()
    from cellscan.recordings.geometry.surface import Surface, signed_distances

    deviation = signed_distances(points, Surface(mesh))
    found = separate(points, deviation, np.asarray(mesh.vertices), 0.005, 0.001)
    assert found.plane is not None and found.plane.normal[2] > 0.999 and abs(found.plane.offset) < 1e-4
    lost = found.mask & is_part
    assert not lost[points[:, 2] > 0.001].any()  # the part stays; of its lowest row (0.5 mm up) almost all
    assert lost.sum() <= 2  # points in the bottom edge's noise, as close to the bottom face as to a wall
    assert found.mask[~is_part].all()  # every table point goes
    near = ~is_part & ~found.outside_box
    assert found.support.sum() == near.sum() + lost.sum() > 0  # the table in the grown box: on the support


def test_report_counts_the_background_and_passes_a_perfect_part(tmp_path: Path) -> None:
    points, is_part = part_on_table()
    merge, ingest = workspace(tmp_path, points)
    out = tmp_path / "report"
    out.mkdir()
    result = report(merge, reference_file(tmp_path), ReportSettings(), out, ingest_dir=ingest)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pass"] and summary["within_tolerance"] == 1.0
    assert summary["points"] == is_part.sum() and summary["background"]["removed"] == (~is_part).sum()
    assert result.counts["background_removed"] == (~is_part).sum()
    assert "no camera poses" in result.notes[-1] and summary["coverage_visible"] is None
    table_ = pq.read_table(out / "deviation.parquet")
    assert table_.column("background").to_pylist() == (~is_part).tolist()

    kept = tmp_path / "kept"
    kept.mkdir()
    report(merge, reference_file(tmp_path), ReportSettings(keep_background=True), kept, ingest_dir=ingest)
    summary = json.loads((kept / "summary.json").read_text())
    assert summary["background"]["removed"] == 0 and summary["points"] > is_part.sum()
    assert summary["within_tolerance"] < 0.995  # the table along the part's lower edges counts as error


def test_coverage_of_what_one_side_of_a_cube_shows(tmp_path: Path) -> None:
    # A camera over the cube's +x+y corner sees the top, +x and +y faces: half the mesh. The cloud covers
    # the top, the +x face and half of the +y face: 5/6 of what is visible, 5/12 of the whole surface.
    mesh = cube_mesh()
    centre = np.full(3, CUBE / 2)
    pose = look_at(centre + 0.4 * np.ones(3) / np.sqrt(3), centre)
    cloud = np.concatenate([face(2, CUBE), face(0, CUBE), face(1, CUBE, upto=CUBE / 2)])
    plane = SupportPlane(np.array([0.0, 0.0, 1.0]), 0.0, 0)
    found = coverage(cloud, mesh, np.asarray(mesh.vertices), plane, Viewpoints(pose[None], CAMERA, 0.2, 0.6))
    assert found.visible_share == pytest.approx(0.5, abs=0.01)
    assert found.of_visible == pytest.approx(5 / 6, abs=0.01)
    # The measured faces also cover 1.5 mm strips of their unmeasured neighbours: about 2 % more.
    assert found.surface == pytest.approx(5 / 12 + 0.018, abs=0.005)


def test_a_reference_in_millimetres_or_a_wrong_pose_is_an_error(tmp_path: Path) -> None:
    points, _ = part_on_table()
    merge, ingest = workspace(tmp_path, points)
    out = tmp_path / "report"
    out.mkdir()
    mm = reference_file(tmp_path, scale=1000.0)
    with pytest.raises(
        ReportError,
        match=r"cube.stl: the reference is 173 m across but the whole cloud only "
        r"0.5\d\d m: it is probably in millimetres; convert it to metres",
    ):
        report(merge, mm, ReportSettings(), out, ingest_dir=ingest)
    away = ReportSettings(base_T_part=tuple(np.r_[1, 0, 0, 1100, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1.0]))
    with pytest.raises(
        ReportError,
        match=r"only 0 of the \d+ points, which span .* lie in it; check the part "
        r"pose .*; its translation is 1100 m: millimetres given as metres\?",
    ):
        report(merge, reference_file(tmp_path), away, out, ingest_dir=ingest)
    # Points around the reference, none of them near it: an offset or a turn beyond the comparison distance.
    cube = np.asarray(cube_mesh().vertices)
    with pytest.raises(
        ReportError,
        match=r"part.stl: only 0.0% of the 500 points around the reference lie "
        r"within 5.0 mm of it: the part pose is probably off by more than that",
    ):
        check_pose(Path("part.stl"), cube, np.full((500, 3), CUBE / 2), np.full(500, 0.02), np.eye(4), 0.005)
    assert not list(out.iterdir())  # nothing half-written


def test_check_points_and_planes_are_read_with_clear_errors(tmp_path: Path) -> None:
    good = tmp_path / "points.csv"
    good.write_text("name,x,y,z\n# a comment\ntop,0.05,0.05,0.1\nside, 0.1,0.05,0.05\n")
    assert read_check_points(good) == (("top", 0.05, 0.05, 0.1), ("side", 0.1, 0.05, 0.05))
    bad = tmp_path / "bad.csv"
    bad.write_text("top,0.05,0.05\n")
    with pytest.raises(
        ReportError,
        match=r"bad.csv: line 1: expected name,x,y,z \(metres, the reference's "
        r"frame\), got 'top,0.05,0.05'",
    ):
        read_check_points(bad)
    bad.write_text("a,0,0,0\na,1,1,1\n")
    with pytest.raises(ReportError, match=r"bad\.csv: line 2: check point 'a' is given twice"):
        read_check_points(bad)
    assert parse_plane("y=0.05", "--section") == (0.0, 0.05, 0.0, 0.0, 1.0, 0.0)
    assert parse_plane("0,0,0.02,0,0,1", "--section") == (0.0, 0.0, 0.02, 0.0, 0.0, 1.0)
    with pytest.raises(ReportError, match=r"--section: 'w=1': expected x=V, y=V or z=V \(metres\)"):
        parse_plane("w=1", "--section")
    with pytest.raises(ReportError, match=r"--section: '0,0,0,0,0,0': the normal nx,ny,nz is zero"):
        parse_plane("0,0,0,0,0,0", "--section")


def bumped_scan(tmp_path: Path) -> tuple[Path, Path, Path]:
    """The cube on its table with a 1 mm bump on its top, and a camera over its corner."""
    points, _ = part_on_table()
    r = np.linalg.norm(points[:, :2] - [0.03, 0.03], axis=1)
    top = np.isclose(points[:, 2], CUBE) & (r < 0.01)
    points[top, 2] += 0.001 * (1 - (r[top] / 0.01) ** 2)
    centre = np.full(3, CUBE / 2)
    merge, ingest = workspace(tmp_path, points, [look_at(centre + 0.4 * np.ones(3) / np.sqrt(3), centre)])
    return merge, ingest, reference_file(tmp_path)


def test_check_points_sections_and_labels_in_the_report(tmp_path: Path) -> None:
    merge, ingest, reference = bumped_scan(tmp_path)
    out = tmp_path / "report"
    out.mkdir()
    settings = ReportSettings(
        check_points=(("bump", 0.03, 0.03, CUBE), ("corner", 0.095, 0.095, CUBE), ("under", 0.05, 0.05, 0.0)),
        sections=("y=0.03",),
    )
    report(merge, reference, settings, out, ingest_dir=ingest)
    summary = json.loads((out / "summary.json").read_text())
    readings = {c["name"]: c["deviation_mm"] for c in summary["check_points"]}
    assert readings["bump"] == pytest.approx(1.0, abs=0.05) and abs(readings["corner"]) < 1e-5
    assert readings["under"] is None  # the bottom face is not measured
    (section,) = summary["sections"]
    assert section["plane"] == "y=0.03" and section["max_mm"] == pytest.approx(1.0, abs=0.05)
    page = (out / "report.html").read_text()
    assert "<h2>Check points</h2>" in page and "<h2>Section y=0.03</h2>" in page
    assert re.search(r'"text": "#1 \+(0\.9[89]|1\.00) mm"', page) and re.search(
        r'"text": "bump \+0\.9\d\d mm"', page
    )
    assert "x +0.00 mm, y +0.00 mm, z +0.00 mm; roll +0.000°" in page  # the part pose, mm and degrees


@pytest.mark.slow
def test_a_simulated_1_mm_bump_fails_at_its_spot(tmp_path: Path) -> None:
    from cellscan.pipeline.runner import run_pipeline
    from cellscan.recordings.sim.depth_camera import DepthNoiseModel
    from cellscan.recordings.sim.scan import SimScanSpec, simulate_capture
    from cellscan.recordings.sim.scenes import scene_path

    # Part D's base plate, clear of its tubes and spheres; the reference STL has no bump.
    defect = (0.045, 0.045, 0.02, 0.02, 0.001)
    spec = SimScanSpec(
        scene="part_d",
        kind="raster",
        width=424,
        height=240,
        noise=DepthNoiseModel.preset("exact"),
        defect=defect,
    )
    simulate_capture(tmp_path / "scan", spec, max_frames=30)
    settings = ReportSettings(base_T_part=tuple(spec.base_T_part.ravel().tolist()))
    sources = {"recording": tmp_path / "scan", "reference": scene_path("part_d")}
    run_pipeline(tmp_path / "ws", "report", {"report": settings}, sources)
    summary = json.loads((tmp_path / "ws" / "report" / "summary.json").read_text())
    assert not summary["pass"] and summary["within_tolerance"] < 0.99
    page = (tmp_path / "ws" / "report" / "report.html").read_text()
    first = re.search(r"<tr><td>1</td><td>\[([-0-9., ]+)\]</td><td>\+([0-9.]+)</td>", page)
    assert first is not None
    centre = np.array([float(v) for v in first.group(1).split(",")]) / 1e3
    spot = spec.base_T_part[:3, :3] @ np.array(defect[:3]) + spec.base_T_part[:3, 3]
    assert np.linalg.norm(centre[:2] - spot[:2]) < 0.003 and 0.8 < float(first.group(2)) <= 1.05
