"""The report stage's deviation rules, statistics, best fit, and the report/run commands."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from click.testing import CliRunner
from factory import DATA, EndToEnd

from cellscan.pipeline.cli import cli
from cellscan.recordings.geometry.surface import sample_surface
from cellscan.recordings.sim import scripted
from cellscan.recordings.sim.scenes import scene_path
from cellscan.stages.report.deviation import (
    Reference,
    best_fit,
    deviations,
    load_reference,
    statistics,
)
from cellscan.stages.report.errors import ReportError


def box_reference() -> Reference:
    mesh = o3d.geometry.TriangleMesh.create_box(0.1, 0.1, 0.1)
    mesh.compute_triangle_normals()
    return Reference(Path("box"), mesh, np.asarray(mesh.vertices), None)


def plane_cloud(spacing: float, normals: bool) -> Reference:
    g = np.arange(-0.05, 0.05 + 1e-9, spacing)
    xx, yy = np.meshgrid(g, g)
    points = np.column_stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)])
    return Reference(
        Path("plane"), None, points, np.tile([0.0, 0.0, 1.0], (len(points), 1)) if normals else None
    )


def test_mesh_deviation_is_signed_point_to_triangle() -> None:
    points = np.array([[0.05, 0.05, 0.101], [0.05, 0.05, 0.099], [0.102, 0.05, 0.05]])
    d, signed = deviations(points, box_reference())
    assert signed
    np.testing.assert_allclose(d, [0.001, -0.001, 0.002], atol=1e-6)


def test_cloud_deviation_uses_a_local_plane_not_the_nearest_point() -> None:
    points = np.array([[0.0013, 0.0017, 0.001], [0.0201, -0.0133, -0.0005]])  # between reference points
    d_unsigned, signed = deviations(points, plane_cloud(0.004, normals=False))
    assert not signed
    np.testing.assert_allclose(d_unsigned, [0.001, 0.0005], atol=1e-9)
    nearest = np.min(np.linalg.norm(plane_cloud(0.004, False).points[None] - points[:, None], axis=2), axis=1)
    assert np.all(nearest > d_unsigned + 0.0002)  # plain nearest neighbour overstates by the spacing
    d_signed, signed = deviations(points, plane_cloud(0.004, normals=True))
    assert signed
    np.testing.assert_allclose(d_signed, [0.001, -0.0005], atol=1e-9)


def test_statistics_in_millimetres() -> None:
    s = statistics(np.array([0.001, -0.001, 0.0002, -0.0002]), tolerance_m=0.0005)
    assert s["mean_mm"] == pytest.approx(0.0) and s["max_mm"] == pytest.approx(1.0)
    assert s["rms_mm"] == pytest.approx(np.sqrt((1 + 1 + 0.04 + 0.04) / 4))
    assert s["within_tolerance"] == 0.5
    with pytest.raises(ReportError, match="no point lies within the comparison distance"):
        statistics(np.array([]), 0.0005)


def test_best_fit_recovers_a_known_offset() -> None:
    reference = box_reference()
    samples, _ = sample_surface(reference.mesh, 20000, seed=1)  # type: ignore[arg-type]
    transform = best_fit(samples + np.array([0.0007, -0.0004, 0.0003]), reference, 0.005)
    np.testing.assert_allclose(transform[:3, 3], [-0.0007, 0.0004, -0.0003], atol=5e-5)


def test_reference_errors(tmp_path: Path) -> None:
    with pytest.raises(ReportError, match="no such reference file"):
        load_reference(tmp_path / "none.stl", np.eye(4))
    empty = tmp_path / "empty.ply"
    empty.write_text(
        "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    )
    with pytest.raises(ReportError, match="holds no triangles and no points"):
        load_reference(empty, np.eye(4))


@pytest.mark.slow
def test_run_end_to_end_on_a_simulated_scan(end_to_end: EndToEnd) -> None:
    ws = end_to_end.ws
    assert "report: " in end_to_end.output and "best fit:" in end_to_end.output
    summary = json.loads((ws / "report" / "summary.json").read_text())
    for key in (
        "points",
        "frames",
        "mean_mm",
        "rms_mm",
        "std_mm",
        "p50_mm",
        "p95_mm",
        "p99_mm",
        "max_mm",
        "within_tolerance",
        "coverage",
        "timings_s",
    ):
        assert key in summary
    assert summary["frames"] == 6 and summary["signed"] and summary["reference"]["kind"] == "mesh"
    assert abs(summary["mean_mm"]) < 0.5 and summary["p50_mm"] < 0.5
    assert (ws / "report" / "deviation.ply").is_file() and (ws / "report" / "deviation.parquet").is_file()
    again = CliRunner().invoke(cli, end_to_end.args)
    assert again.exit_code == 0 and "up to date" in again.output


def test_report_needs_a_merge(tmp_path: Path) -> None:
    result = CliRunner().invoke(
        cli, ["report", "-o", str(tmp_path / "ws"), "--reference", str(scene_path("part_a"))]
    )
    assert (
        result.exit_code == 1
        and "ws/merge: no manifest.json; run `cellscan merge` into this workspace first" in result.output
    )


@pytest.mark.slow
def test_compare_sets_methods_side_by_side(tmp_path: Path) -> None:
    pose = ",".join(str(v) for v in (*scripted.DEFAULT_BASE_T_PART[:3, 3], 0, 0, 0))
    reference = str(scene_path("part_a"))
    workspaces = []
    for method in ("cylinder", "tsdf"):
        ws = tmp_path / method
        assert (
            CliRunner().invoke(cli, ["ingest", str(DATA / "sim_part_a.mcap"), "-o", str(ws)]).exit_code == 0
        )
        assert CliRunner().invoke(cli, ["merge", "-o", str(ws), "--method", method]).exit_code == 0
        # A baseline has no predicted uncertainty: its report must still be written.
        result = CliRunner().invoke(
            cli, ["report", "-o", str(ws), "--reference", reference, "--part-pose", pose]
        )
        assert result.exit_code == 0, result.output
        workspaces += ["--compare", str(ws)]
    result = CliRunner().invoke(cli, ["report", "-o", str(tmp_path / "cmp"), *workspaces])
    assert result.exit_code == 0, result.output
    page = (tmp_path / "cmp" / "compare.html").read_text()
    assert "the paper's Table 2" in page and "<th>cylinder</th><th>tsdf</th>" in page
    assert "the same scale for every run" in page
    missing = CliRunner().invoke(cli, ["report", "-o", str(tmp_path / "x"), "--compare", str(tmp_path)])
    assert missing.exit_code == 1 and "summary.json: missing; run `cellscan report`" in missing.output


def test_loglog_plot_keeps_its_reference_line_in_the_frame(tmp_path: Path) -> None:
    # Errors that fall slower than 1/sqrt(n): the reference line ends below every point.
    from cellscan.reports.figures import HEIGHT, MARGIN, loglog_svg

    path = tmp_path / "plot.svg"
    loglog_svg([[3, 1.3], [100, 0.4], [2000, 0.16]], path, "n", "error (mm)", "title")
    svg = path.read_text()
    line = re.search(r'<line x1="[\d.]+" y1="([\d.]+)" x2="[\d.]+" y2="([\d.]+)" stroke="#c33"', svg)
    assert line is not None
    assert all(MARGIN <= float(y) <= HEIGHT - MARGIN for y in line.groups())
    assert svg.count("<circle") == 3
