"""Our deviations agree with Debian's CloudCompare (C2M, and C2C with the least-squares local model).

Runs where CloudCompare is installed; CI installs it (``.ci/run``), so there it always runs.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from factory import DATA

from cellscan.stages.report.deviation import Reference, deviations

CLOUDCOMPARE = shutil.which("CloudCompare") or shutil.which("cloudcompare")
pytestmark = pytest.mark.skipif(
    CLOUDCOMPARE is None and not os.environ.get("CI"), reason="CloudCompare not installed"
)
BASE = [
    "-SILENT",
    "-NO_TIMESTAMP",
    "-AUTO_SAVE",
    "OFF",
    "-C_EXPORT_FMT",
    "ASC",
    "-PREC",
    "9",
    "-SEP",
    "SPACE",
    "-ADD_HEADER",
]


def cloudcompare(tmp_path: Path, *args: str) -> np.ndarray:
    assert CLOUDCOMPARE is not None, "CI must install CloudCompare (Debian package cloudcompare)"
    env = {**os.environ, "QT_QPA_PLATFORM": "offscreen"}
    subprocess.run(
        [CLOUDCOMPARE, *BASE, *args], cwd=tmp_path, env=env, check=True, capture_output=True, timeout=300
    )
    return np.loadtxt(tmp_path / "out.asc", skiprows=1)


def write_cloud(path: Path, points: np.ndarray) -> None:
    o3d.io.write_point_cloud(
        path, o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)), write_ascii=False
    )


def test_cloud_to_mesh_signed(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    mesh = o3d.geometry.TriangleMesh.create_box(0.1, 0.06, 0.04)
    mesh.compute_triangle_normals()
    o3d.io.write_triangle_mesh(tmp_path / "part.stl", mesh)
    points = rng.uniform([0, 0, 0], [0.1, 0.06, 0.04], (3000, 3))
    points[:, 2] = 0.04 + rng.normal(0, 0.001, 3000)  # around the top face, both sides
    write_cloud(tmp_path / "measured.ply", points)
    cc = cloudcompare(
        tmp_path, "-O", "measured.ply", "-O", "part.stl", "-C2M_DIST", "-SAVE_CLOUDS", "FILE", "out.asc"
    )
    ours, signed = deviations(
        cc[:, :3], Reference(tmp_path / "part.stl", mesh, np.asarray(mesh.vertices), None)
    )
    assert signed
    assert abs(ours.mean() - cc[:, 3].mean()) < 1e-6
    np.testing.assert_allclose(ours, cc[:, 3], atol=1e-6)


def test_cloud_to_cloud_least_squares_local_model(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    g = np.arange(-0.05, 0.05, 0.002)
    xx, yy = np.meshgrid(g, g)
    reference = np.column_stack([xx.ravel(), yy.ravel(), (0.003 * np.sin(40 * xx) * np.cos(30 * yy)).ravel()])
    measured = (
        reference[rng.choice(len(reference), 3000)] + rng.normal(0, 0.0005, (3000, 3)) + [0.0007, 0.0003, 0.0]
    )
    write_cloud(tmp_path / "reference.ply", reference)
    write_cloud(tmp_path / "measured.ply", measured)
    cc = cloudcompare(
        tmp_path,
        "-O",
        "measured.ply",
        "-O",
        "reference.ply",
        "-C2C_DIST",
        "-MODEL",
        "LS",
        "KNN",
        "6",
        "-POP_CLOUDS",
        "-SAVE_CLOUDS",
        "FILE",
        "out.asc",
    )
    ours, signed = deviations(cc[:, :3], Reference(tmp_path / "reference.ply", None, reference, None))
    assert not signed
    assert abs(ours.mean() - cc[:, 3].mean()) < 1e-6


def test_merged_cloud_against_the_part_mesh(tmp_path: Path) -> None:
    """The pipeline's own output: a merged scan of part A against its CAD mesh."""
    from cellscan.pipeline.runner import run_stage
    from cellscan.recordings.geometry.ply import read_ply
    from cellscan.recordings.sim import scripted
    from cellscan.recordings.sim.scenes import load
    from cellscan.stages.ingest import IngestSettings
    from cellscan.stages.merge import MergeSettings

    ws = tmp_path / "ws"
    run_stage(ws, "ingest", IngestSettings(), {"recording": DATA / "sim_part_a.mcap"})
    run_stage(ws, "merge", MergeSettings(), {})
    ply = read_ply(ws / "merge" / "cloud.ply")
    points = np.column_stack([ply["x"], ply["y"], ply["z"]])
    mesh = load("part_a")
    mesh.transform(scripted.DEFAULT_BASE_T_PART)
    mesh.compute_triangle_normals()
    ours, _ = deviations(points, Reference(Path("part_a"), mesh, np.asarray(mesh.vertices), None))
    near = np.abs(ours) < 0.005  # the part, not the table
    o3d.io.write_triangle_mesh(tmp_path / "part.stl", mesh)
    write_cloud(tmp_path / "measured.ply", points[near])
    cc = cloudcompare(
        tmp_path, "-O", "measured.ply", "-O", "part.stl", "-C2M_DIST", "-SAVE_CLOUDS", "FILE", "out.asc"
    )
    ours_cc, _ = deviations(cc[:, :3], Reference(Path("part_a"), mesh, np.asarray(mesh.vertices), None))
    # Point by point: Embree's float32 closest points alone were tens of um off on thin triangles.
    np.testing.assert_allclose(np.abs(ours_cc), np.abs(cc[:, 3]), atol=1e-6)
    # The sign is ill-defined where part A's overlapping solids share faces (non-manifold): a few
    # points there may get the other sign than CloudCompare's, so the signed means are compared
    # over the others (a millimetre point of either sign moves a mean over all by microns).
    same = np.sign(ours_cc) == np.sign(cc[:, 3])
    assert np.mean(same) > 0.995
    assert abs(ours_cc[same].mean() - cc[same, 3].mean()) < 1e-6
